"""Training in segments, for every registered agent: resumable checkpoints, TensorBoard
logging, periodic deterministic evaluation and the best model (model §4, §5).

`train_in_segments` runs a seed batch's records (PPO updates, off-policy logging
cycles) in segments of `checkpoint_every` records, each one compiled scan
(`core.compiled_segment`: one program for every segment of a run). Between segments, on
the host:

- the current policies are evaluated on a fixed set of common-random-number episodes
  (`eval_episodes`, key `eval_seed`: the same draws every time), giving the evaluation
  curve; the policies of the segment with the lowest mean evaluation cost (over seeds)
  are kept in ``DIR/best/`` (the `agents.checkpoint` format);
- every new record and evaluation goes to TensorBoard event files in
  ``DIR/tensorboard/`` (tensorboardX) and, with `wandb_project`, to Weights & Biases;
- the train state and the history (metrics, curve, best) are saved by orbax's
  `CheckpointManager` in ``DIR/checkpoints/<records done>/`` (atomic, the last
  `max_to_keep` kept).

`resume=True` restores the latest saved segment and goes on: the segments are the same
programs on the same restored state, so a run killed and resumed ends bit-identical to
one that was not (tested by killing `sc3jax train` with SIGKILL).

The seeds are sharded over every visible device (`sc3jax.devices`), also over several
processes after `jax.distributed.initialize`: every process runs each segment's program
on its slice, and process 0 alone evaluates, logs and writes (its checkpoint manager the
only one); what it restores or finds is broadcast, so every process returns the same run.
"""

from __future__ import annotations

import dataclasses
import math
import shutil
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

from sc3jax import devices
from sc3jax.agents import checkpoint
from sc3jax.agents.core import broadcast_scenarios, compiled_segment, options_key
from sc3jax.agents.registry import seed_schemes, spec_of
from sc3jax.evaluation.evaluate import evaluate
from sc3jax.files import write_atomic
from sc3jax.loop.scenario import Scenario

Array = jax.Array

#: Segments of a run when `checkpoint_every` is not given.
DEFAULT_SEGMENTS = 10
CHECKPOINTS, TENSORBOARD, BEST, WANDB = "checkpoints", "tensorboard", "best", "wandb"


@dataclasses.dataclass(frozen=True)
class SegmentPlan:
    """How a run is cut and watched.

    Attributes:
      checkpoint_every: records per segment (0: `DEFAULT_SEGMENTS` segments).
      eval_episodes: evaluation episodes after every segment (0: no evaluation, no best/).
      eval_seed: seed of the evaluation's draws (fixed for the whole run).
      max_to_keep: saved segments kept on disk.
      tensorboard: write TensorBoard event files.
      wandb_project: also log to this Weights & Biases project (the `wandb` extra; its
        files under DIR/wandb, the run resumed with the training; `WANDB_MODE=offline`
        logs without a network).
    """

    checkpoint_every: int = 0
    eval_episodes: int = 100
    eval_seed: int = 0
    max_to_keep: int = 2
    tensorboard: bool = True
    wandb_project: str | None = None

    def segment_length(self, num_records: int) -> int:
        every = self.checkpoint_every or math.ceil(num_records / DEFAULT_SEGMENTS)
        return max(1, min(every, num_records))


@dataclasses.dataclass
class SegmentedRun:
    """What `train_in_segments` returns (the same on every process): the final
    seed-batched train states (host copies), the per-record metrics (each (seeds,
    records)), the evaluation curve (one dict per segment: records, env_steps, eval_cost
    (mean over seeds), eval_cost_seeds) and the best segment's record count (None without
    evaluation)."""

    states: Any
    metrics: dict[str, np.ndarray]
    curve: list[dict[str, Any]]
    best_records: int | None
    resumed_from: int  # records restored from a checkpoint (0: a fresh run)


def _manager(run_dir: Path, plan: SegmentPlan) -> Any:
    """Process 0's checkpoint manager (the only one: the states it saves are host copies)."""
    import orbax.checkpoint as ocp

    only_primary = ocp.options.MultiprocessingOptions(primary_host=0, active_processes={0})
    options = ocp.CheckpointManagerOptions(max_to_keep=plan.max_to_keep, create=True,
                                           multiprocessing_options=only_primary)  # fmt: skip
    return ocp.CheckpointManager((run_dir / CHECKPOINTS).absolute(), options=options)


def latest_segment(run_dir: str | Path) -> int | None:
    """Records done in the latest saved segment of the run in `run_dir` (None: none)."""
    if not (Path(run_dir) / CHECKPOINTS).is_dir():
        return None
    return _manager(Path(run_dir), SegmentPlan()).latest_step()


def train_in_segments(
    run_dir: str | Path,
    keys: Array,
    scenario: Scenario,
    config: Any,
    plan: SegmentPlan,
    resume: bool = False,
    progress: Callable[[str], None] | None = None,
    compiler_options: dict | None = None,
) -> SegmentedRun:
    """Train len(keys) agents of `config` on `scenario`, segment by segment (module doc).

    Args:
      run_dir: the run's directory (checkpoints/, tensorboard/, best/ go there).
      keys: (seeds,) training keys.
      scenario: one unbatched scenario shared by the seeds.
      config: any registered agent's config.
      plan: segment length, evaluation and logging.
      resume: continue from the latest saved segment in `run_dir` (a fresh run if none).
      progress: called with a one-line progress report after every segment.
      compiler_options: passed to XLA (e.g. `core.FAST_COMPILE`).

    Returns:
      The `SegmentedRun`.
    """
    import orbax.checkpoint as ocp

    run_dir = Path(run_dir)
    spec = spec_of(config)
    total, seeds = spec.num_records(config), int(keys.shape[0])
    length = plan.segment_length(total)
    # the seeds sharded over every visible device (padded copies dropped before saving)
    mesh = devices.batch_mesh()
    scenarios = devices.spread(broadcast_scenarios(scenario, seeds), mesh)
    segment = compiled_segment(spec.make_step, config, length, True,
                               options_key(compiler_options), mesh)  # fmt: skip
    primary = devices.is_primary()
    manager = _manager(run_dir, plan) if primary else None
    start = devices.primary_json(manager.latest_step() if primary and resume else None)
    # a fresh run starts where `train` does; a resumed one restores into a template
    first = spec.first_state if start is None else spec.init_state
    init = jax.jit(devices.map_blocks(lambda k, s: first(k, s, config), mesh),
                   compiler_options=compiler_options or None)  # fmt: skip
    state = init(devices.spread(keys, mesh), scenarios)
    history: dict[str, Any] = {"records": 0, "metrics": {}, "curve": [], "best": None}
    if start is not None:
        template = _host_seeds(state, seeds)
        if primary:
            items = ocp.args.Composite(state=ocp.args.StandardRestore(template),
                                       history=ocp.args.JsonRestore())  # fmt: skip
            restored = manager.restore(start, args=items)
            template, history = restored.state, dict(restored.history)
        restored_state = devices.primary_tree(jax.tree.map(np.asarray, template))
        state = devices.spread(checkpoint.with_typed_key(restored_state), mesh)
        history = devices.primary_json(history)
    resumed_from = history["records"]
    writers = _writers(run_dir, plan, config) if primary else []
    clock, clock_records = time.perf_counter(), history["records"]
    while history["records"] < total:
        active = min(length, total - history["records"])
        state, metrics = segment(state, scenarios, np.int32(active))
        new = {k: np.asarray(v)[:seeds, :active] for k, v in devices.to_host(metrics).items()}
        _append(history, new, active)
        seeds_state = _host_seeds(state, seeds)
        if plan.eval_episodes:
            _evaluate_segment(run_dir, history, seeds_state, scenario, config, plan)
        if primary:
            _log(writers, history, new)
            items = ocp.args.Composite(state=ocp.args.StandardSave(seeds_state),
                                       history=ocp.args.JsonSave(history))  # fmt: skip
            manager.save(history["records"], args=items)
            manager.wait_until_finished()
        if progress is not None and primary:
            rate = (history["records"] - clock_records) / max(time.perf_counter() - clock, 1e-9)
            progress(_progress_line(history, total, rate, config))
    if primary:
        manager.close()
    for writer in writers:
        writer.close()
    metrics = {k: np.asarray(v) for k, v in history["metrics"].items()}
    best = history["best"]["records"] if history["best"] else None
    final = checkpoint.with_typed_key(_host_seeds(state, seeds))  # the same on every process
    return SegmentedRun(final, metrics, history["curve"], best, resumed_from)


def _host_seeds(state: Any, seeds: int) -> Any:
    """NumPy copies of the real seeds' states (padding dropped, keys as raw key data) on
    every process: what is saved, evaluated and restored into."""
    host = devices.to_host(checkpoint.with_raw_key(state))
    return jax.tree.map(lambda leaf: np.asarray(leaf)[:seeds], host)


def _append(history: dict[str, Any], new: dict[str, np.ndarray], active: int) -> None:
    """Add a segment's metrics ((seeds, active) each) to the history, as JSON lists
    (float32 values are exact as Python floats, so a restored history is bit-identical)."""
    for name, values in new.items():
        rows = history["metrics"].setdefault(name, [[] for _ in range(values.shape[0])])
        for row, seed_values in zip(rows, values.tolist(), strict=True):
            row.extend(seed_values)
    history["records"] += active


def _evaluate_segment(
    run_dir: Path, history: dict[str, Any], state: Any, scenario: Scenario, config: Any,
    plan: SegmentPlan,
) -> None:  # fmt: skip
    """Evaluate every seed's current policy (host copies, `_host_seeds`) on the run's
    fixed draws and keep the best: by process 0, its costs broadcast to the others."""
    costs = None
    if devices.is_primary():
        key = jax.random.PRNGKey(plan.eval_seed)
        agents = seed_schemes(checkpoint.with_typed_key(state), config)
        costs = [evaluate(scenario, agent, key, episodes=plan.eval_episodes).cost_mean
                 for agent in agents]  # fmt: skip
    costs = devices.primary_json(costs)
    mean = float(np.mean(costs))
    steps = int(np.max([row[-1] for row in history["metrics"]["env_steps"]]))
    history["curve"].append({"records": history["records"], "env_steps": steps,
                             "eval_cost": mean, "eval_cost_seeds": costs})  # fmt: skip
    best = history["best"]
    if math.isfinite(mean) and (best is None or mean < best["eval_cost"]):
        history["best"] = {"records": history["records"], "eval_cost": mean}
        if devices.is_primary():
            _save_best(run_dir, checkpoint.with_typed_key(state), config, scenario)


def _save_best(run_dir: Path, state: Any, config: Any, scenario: Scenario) -> None:
    """Write best/ via a fresh directory, then swap it in (a kill leaves one whole copy)."""
    target, fresh, old = run_dir / BEST, run_dir / f"{BEST}.new", run_dir / f"{BEST}.old"
    for leftover in (fresh, old):
        shutil.rmtree(leftover, ignore_errors=True)
    checkpoint.save(fresh, state, config, scenario)
    if target.exists():
        target.rename(old)
    fresh.rename(target)
    shutil.rmtree(old, ignore_errors=True)


def _writers(run_dir: Path, plan: SegmentPlan, config: Any) -> list[Any]:
    """The metric sinks of a run, each with tensorboardX's `add_scalar`/`flush`/`close`."""
    writers: list[Any] = []
    if plan.tensorboard:
        from tensorboardX import SummaryWriter

        writers.append(SummaryWriter(str(run_dir / TENSORBOARD)))
    if plan.wandb_project is not None:
        writers.append(_WandbWriter(run_dir, plan.wandb_project, config))
    return writers


class _WandbWriter:
    """A Weights & Biases run behind tensorboardX's writer methods; its id is kept in
    DIR/wandb/run_id, so that a resumed training continues the same W&B run."""

    def __init__(self, run_dir: Path, project: str, config: Any) -> None:
        import wandb

        folder = run_dir / WANDB
        folder.mkdir(parents=True, exist_ok=True)
        id_file = folder / "run_id"
        if not id_file.exists():
            write_atomic(id_file, uuid.uuid4().hex[:12])  # a new W&B run id
        self._run = wandb.init(project=project, dir=str(run_dir), id=id_file.read_text(),
                               resume="allow", config=dataclasses.asdict(config))  # fmt: skip

    def add_scalar(self, tag: str, value: float, step: int) -> None:
        self._run.log({tag: value}, step=step)

    def flush(self) -> None:
        pass  # wandb sends in the background

    def close(self) -> None:
        self._run.finish()


def _log(writers: list[Any], history: dict[str, Any], new: dict[str, np.ndarray]) -> None:
    """Every new record's finite metrics (mean over seeds, and per seed when several) at
    its env-step count, and the segment's evaluation, in increasing steps (W&B needs that)."""
    steps = new["env_steps"].max(axis=0)
    seeds = new["env_steps"].shape[0]
    scalars: list[tuple[str, float, int]] = []
    for r, step in enumerate(steps.tolist()):
        for name, values in new.items():
            if name == "env_steps":
                continue
            column = values[:, r].astype(np.float64)
            scalars.append((f"train/{name}", _nanmean(column), step))
            for i in range(seeds if seeds > 1 else 0):
                scalars.append((f"train_seed{i}/{name}", float(column[i]), step))
    if history["curve"] and history["curve"][-1]["records"] == history["records"]:
        point = history["curve"][-1]
        scalars.append(("eval/cost", point["eval_cost"], point["env_steps"]))
    # a NaN metric means "none this record" (no episode ended): a gap, not a value
    scalars = [(tag, value, step) for tag, value, step in scalars if np.isfinite(value)]
    for writer in writers:
        for tag, value, step in scalars:
            writer.add_scalar(tag, value, step)
        writer.flush()


def _nanmean(values: np.ndarray) -> float:
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if finite.size else float("nan")


def _progress_line(history: dict[str, Any], total: int, rate: float, config: Any) -> str:
    done = history["records"]
    steps = int(np.max([row[-1] for row in history["metrics"]["env_steps"]]))
    per_record = steps / max(done, 1)
    eta = (total - done) / rate if rate > 0 else float("nan")
    text = (f"[{spec_of(config).name}] {steps}/{int(per_record * total)} env-steps  "
            f"{rate * per_record:.0f} steps/s  ETA {eta:.0f} s")  # fmt: skip
    if history["curve"]:
        text += f"  eval cost {history['curve'][-1]['eval_cost']:.4g}"
    return text
