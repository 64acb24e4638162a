"""data_pipeline: Bridge-format RLDS episodes in, validated `(s, a*, I)` tuples and preference data out.

TensorFlow (through tensorflow-datasets) is used only here, and only on the CPU, to read RLDS.
Imports `rmjax` for the shared action vocabulary; knows nothing of model internals.
"""
