"""Confidence intervals over seeds and the tables the figure scripts print."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

#: Two-sided 95% Student-t quantiles t_{0.975, df}, df = 1..30 (CI over a few seeds).
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179,
         2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064,
         2.060, 2.056, 2.052, 2.048, 2.045, 2.042)  # fmt: skip


def t_ci95(values: Sequence[float]) -> float:
    """Half-width of the 95% Student-t CI of the mean of `values` (finite ones); 0 for a
    single value (no spread to estimate)."""
    xs = [float(v) for v in values if math.isfinite(float(v))]
    n = len(xs)
    if n < 2:
        return 0.0
    mean = sum(xs) / n
    sd = math.sqrt(sum((x - mean) ** 2 for x in xs) / (n - 1))
    t = _T975[n - 2] if n - 1 <= len(_T975) else 1.96
    return t * sd / math.sqrt(n)


def add_seed_ci(rows: list[dict], axes: Sequence[str], metric: str, scheme: str = "drl") -> None:
    """Add `<metric>_ci95` to each `scheme` row: the 95% Student-t CI over its seeds
    (`<scheme>_seed<i>` rows of the same grid point; 0 with one seed)."""
    per_point: dict[tuple, list[float]] = {}
    for r in rows:
        if r["scheme"].startswith(f"{scheme}_seed"):
            per_point.setdefault(tuple(r[a] for a in axes), []).append(float(r[metric]))
    for r in rows:
        if r["scheme"] == scheme:
            r[f"{metric}_ci95"] = t_ci95(per_point.get(tuple(r[a] for a in axes), []))


def fmt_cost(r: dict) -> str:
    """'mean ± CI' of a row's cost, with its diverged share when there is one."""
    text = f"{r['cost_mean']:.4g} ± {r['cost_ci95']:.2g}"
    if r["diverged"] > 0:
        text += f" ({r['diverged']:.1%} div)"
    return text


def _by_point(rows: Sequence[dict], x: str, group: str = "scheme") -> tuple[dict, list[float]]:
    """{(x value, group value): row} and the sorted x values."""
    return {(float(r[x]), r[group]): r for r in rows}, sorted({float(r[x]) for r in rows})


def metric_table(
    rows: Sequence[dict],
    x: str,
    schemes: Sequence[str],
    metrics: Sequence[str],
    *,
    x_label: str,
    x_transform: Callable[[float], float] = float,
) -> str:
    """Per x value: each scheme's `metrics` (e.g. state / input cost), '/'-separated."""
    by, xs = _by_point(rows, x)
    width = max(16, 11 * len(metrics) + 2)
    header = f"{x_label:>12}" + "".join(f"{s:>{width}}" for s in schemes)
    lines = [f"{'':>12}  each: {' / '.join(metrics)}", header, "-" * len(header)]
    for xv in xs:
        line = f"{x_transform(xv):>12.4g}"
        for s in schemes:
            r = by.get((xv, s))
            text = " / ".join(f"{r[m]:.4g}" for m in metrics) if r else "-"
            line += f"{text:>{width}}"
        lines.append(line)
    return "\n".join(lines)


#: Marks of the paired verdicts (evaluation.evaluate.paired_verdict) in the tables.
VERDICT_MARKS = {"beats": "<", "trails": ">", "ties": "="}


def cost_table(
    rows: Sequence[dict],
    x: str,
    schemes: Sequence[str],
    *,
    x_label: str,
    x_transform: Callable[[float], float] = float,
    verdict: bool = True,
) -> str:
    """Per x value: each scheme's mean cost ± 95% CI (and diverged share); with `verdict`,
    whether drl beats sensing and communication (lower mean; '*' where the CIs do not
    overlap) and drl's relative gap to greedy and to the prescient bound; the greedy gap
    carries the paired verdict (`VERDICT_MARKS`: < beats, > trails, = ties; 95% CI of the
    per-episode difference on the same draws)."""
    by, xs = _by_point(rows, x)
    width = 32
    header = f"{x_label:>12}" + "".join(f"{s:>{width}}" for s in schemes)
    if verdict:
        header += f"{'drl<sens':>10}{'drl<comm':>10}{'vs greedy':>15}{'vs bound':>10}"
    lines = [header, "-" * len(header)]
    for xv in xs:
        line = f"{x_transform(xv):>12.4g}"
        for s in schemes:
            r = by.get((xv, s))
            line += f"{' ' + fmt_cost(r) if r else '-':>{width}}"
        drl = by.get((xv, "drl"))
        if verdict and drl:
            for other in ("sensing", "communication"):
                o = by.get((xv, other))
                if o is None:
                    line += f"{'-':>10}"
                    continue
                beats = drl["cost_mean"] < o["cost_mean"]
                sure = drl["cost_mean"] + drl["cost_ci95"] < o["cost_mean"] - o["cost_ci95"]
                line += f"{('yes' + ('*' if sure else '')) if beats else 'no':>10}"
            for other, w in (("greedy", 15), ("prescient", 10)):
                o = by.get((xv, other))
                gap = (drl["cost_mean"] / o["cost_mean"] - 1) if o and o["cost_mean"] else None
                text = f"{gap:+.1%}" if gap is not None else "-"
                if other == drl.get("paired_vs"):  # the paired verdict on the same draws
                    text += " " + VERDICT_MARKS[drl["verdict"]]
                line += f"{text:>{w}}"
        lines.append(line)
    return "\n".join(lines)


def gap_table(
    rows: Sequence[dict], x: str, schemes: Sequence[str], *, x_label: str,
    x_transform: Callable[[float], float] = float, reference: str = "prescient",
) -> str:  # fmt: skip
    """Per x value: each scheme's relative gap to the `reference` bound, cost / bound − 1."""
    by, xs = _by_point(rows, x)
    shown = [s for s in schemes if s not in (reference, "full")]
    header = f"{x_label:>12}" + "".join(f"{s:>15}" for s in shown)
    lines = [f"gap to the {reference} bound (cost / bound cost − 1)", header, "-" * len(header)]
    for xv in xs:
        b = by.get((xv, reference))
        line = f"{x_transform(xv):>12.4g}"
        for s in shown:
            r = by.get((xv, s))
            if r is None or b is None or not b["cost_mean"] > 0:
                line += f"{'-':>15}"
                continue
            gap = r["cost_mean"] / b["cost_mean"] - 1
            line += f"{gap:>+15.1%}"
        lines.append(line)
    return "\n".join(lines)


def share_table(
    rows: Sequence[dict], x: str, group: str, labels: dict[str, str], *, x_label: str
) -> str:
    """Per x value: each group's share of sensor 1 ± CI over seeds [cost ± CI]."""
    groups = list(dict.fromkeys(r[group] for r in rows))
    header = f"{x_label:>12}" + "".join(f"{labels.get(g, g)[:34]:>36}" for g in groups)
    lines = [header, "-" * len(header)]
    by, xs = _by_point(rows, x, group)
    for xv in xs:
        line = f"{xv:>12.4g}"
        for g in groups:
            r = by.get((xv, g))
            text = f" {r['share_0']:.3f} ± {r['share_0_ci95']:.2g} [{fmt_cost(r)}]" if r else "-"
            line += f"{text:>36}"
        lines.append(line)
    return "\n".join(lines)


def final_table(final: dict[str, dict]) -> str:
    """One line per scheme: cost ± CI (and diverged share) of a final evaluation."""
    lines = []
    for scheme, res in final.items():
        div = f" ({res['diverged']:.1%} div)" if res["diverged"] > 0 else ""
        lines.append(f"  {scheme:<14}{res['cost_mean']:.4g} ± {res['cost_ci95']:.2g}{div}")
    return "\n".join(lines)
