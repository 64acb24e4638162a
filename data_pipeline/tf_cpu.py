"""TensorFlow and tensorflow-datasets, set up the way the pipeline needs them: quiet, CPU only.

Import `tf` and `tfds` from here, never directly, so the settings apply before TensorFlow loads.
"""

from __future__ import annotations

import os

# Before TensorFlow loads: C++ info logs off, and oneDNN's reordered float math off, which also
# silences its start-up banner (stderr carries only our one-line errors).
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
os.environ.setdefault("TF_ENABLE_ONEDNN_OPTS", "0")

import tensorflow as tf  # noqa: E402
import tensorflow_datasets as tfds  # noqa: E402

tf.get_logger().setLevel("ERROR")  # tfds' own deprecation notices
# TensorFlow only reads files here; the accelerators belong to JAX.
tf.config.set_visible_devices([], "GPU")

__all__ = ["tf", "tfds"]
