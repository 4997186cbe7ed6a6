"""Adapters to other ecosystems: `compat.gym` (gymnasium ``Env``, NumPy in and out) and
`compat.brax` (``brax.envs.base.Env``; needs the ``interop`` extra). Import the one you
need: each pulls in its library."""
