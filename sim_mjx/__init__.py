"""sim_mjx: vectorized WidowX 250 S tabletop tasks in MJX.

`scene` writes the MJCF, `tasks` holds the four SIMPLER-style tasks, `control` turns 7-dim Bridge
actions into joint targets (damped-least-squares IK), `env` is the batched pure reset/step/success
API, `render` the batched JAX ray-caster, `expert` the scripted experts, and `export` writes their
demonstrations as Bridge-format RLDS.
"""

from rmjax import cpu_linalg

# MJX factors the mass matrix and the solver's Hessian, and the IK solves, once per env on every step:
# batched LAPACK calls, which can deadlock under jaxlib < 0.11 on the CPU (see rmjax.cpu_linalg).
cpu_linalg.install()
