"""Deployment at the hub (paper §III-E): `deploy.online` (the jitted online cycle with the
digital twin) and `deploy.export` (a NumPy-only actor file), for every registered agent."""
