"""`rmjax data inspect` on real Bridge V2 episodes, against a direct numpy computation."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from data_pipeline.tf_cpu import tfds
from experiments import cli


def direct_actions(path, split):
    """Every action of the split, read with plain tfds, no rmjax code involved: float64 [N, 7]."""
    ds = tfds.builder_from_directory(path).as_dataset(split=split, decoders={
        "steps": {"observation": {f"image_{i}": tfds.decode.SkipDecoding() for i in range(4)}}})
    return np.array([step["action"] for ep in tfds.as_numpy(ds) for step in ep["steps"]], dtype=np.float64)


@pytest.mark.parametrize("split", ["train", "val"])
def test_inspect_matches_numpy(bridge_debug_dir, split, capsys):
    assert cli.main(["data", "inspect", bridge_debug_dir, "--split", split, "--no-progress"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["episodes"] == 25 and out["steps"] == 250
    assert out["skipped_episodes"] == 0 and out["skipped_reasons"] == {}
    assert out["image_keys"] == ["image_0", "image_1", "image_2", "image_3"]  # has_image_* flags are False
    assert out["image_shape"] == [64, 64, 3]
    assert out["truncated_episodes"] == 25  # the debug set cuts episodes to 10 steps, is_last never set
    acts = direct_actions(bridge_debug_dir, split)
    assert acts.shape == (250, 7)
    stats = out["action_stats"]
    for name, ref in (("q01", np.quantile(acts, 0.01, axis=0)), ("q99", np.quantile(acts, 0.99, axis=0)),
                      ("mean", acts.mean(0)), ("std", acts.std(0)), ("min", acts.min(0)), ("max", acts.max(0))):
        assert len(stats[name]) == 7
        np.testing.assert_allclose(stats[name], ref, rtol=1e-9, atol=1e-12, err_msg=name)
    assert stats["num_transitions"] == 250
    assert out["instructions"] == len({s for s in _instructions(bridge_debug_dir, split)})


def _instructions(path, split):
    ds = tfds.builder_from_directory(path).as_dataset(split=split)
    return [step["language_instruction"].decode() for ep in tfds.as_numpy(ds) for step in ep["steps"]]


def test_console_script_exit_codes(bridge_debug_dir, tmp_path):
    """The installed `rmjax` entry point, as a user runs it: JSON on stdout, exit 0; bad path, exit 2."""
    exe = os.path.join(os.path.dirname(sys.executable), "rmjax")
    ok = subprocess.run([exe, "data", "inspect", bridge_debug_dir, "--compact"], capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["episodes"] == 25
    bad = subprocess.run([exe, "data", "inspect", str(tmp_path / "nope")], capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stdout == ""
    assert bad.stderr.strip().splitlines() == [f"rmjax: error: dataset directory '{tmp_path / 'nope'}' does not exist"]
