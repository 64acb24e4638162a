"""rmjax: action verifiers for robot VLA policies in JAX, after RoboMonkey.

The core library. It imports none of the other packages (`data_pipeline`, `sim_mjx`,
`experiments`); they import it. Start with `rmjax.actions`, the shared action vocabulary.
"""

__version__ = "0.1.0"
