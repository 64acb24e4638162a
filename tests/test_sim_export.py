"""`rmjax sim demos` writes Bridge-format RLDS that the data pipeline reads like real Bridge V2."""

import json

import numpy as np

from data_pipeline.images import decode_image
from data_pipeline.rlds import ReaderConfig, iter_episodes
from experiments import cli


def test_demos_export_and_read_back(tmp_path, capsys):
    out = tmp_path / "demos"
    assert cli.main(["sim", "demos", "--task", "put_carrot_on_plate", "--episodes", "2", "--val-episodes", "1",
                     "--batch-size", "4", "--out", str(out), "--no-progress"]) == 0
    capsys.readouterr()
    assert cli.main(["data", "inspect", str(out), "--compact", "--no-progress"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["episodes"] == 2 and summary["steps"] == 80 and summary["skipped_episodes"] == 0
    assert summary["image_shape"] == [64, 64, 3] and summary["instructions"] == 1
    assert summary["image_keys"] == ["image_0", "image_1", "image_2", "image_3"]  # as Bridge: views 1-3 zeros
    assert summary["truncated_episodes"] == 0  # demos end with is_last
    q01, q99 = np.array(summary["action_stats"]["q01"]), np.array(summary["action_stats"]["q99"])
    assert np.all(q01 <= q99) and summary["action_stats"]["max"][6] == 1.0
    ep = next(iter_episodes(ReaderConfig(str(out), shuffle=False, process_index=0, process_count=1)))
    assert ep.instructions[0] == "put carrot on plate"
    first = decode_image(ep.images[0])
    assert first.mean() > 20 and first.std() > 10  # a rendered scene, not a blank frame
    assert set(np.unique(ep.actions[:, 6])) <= {0.0, 1.0}  # Bridge gripper: absolute open/closed
    capsys.readouterr()
    assert cli.main(["data", "inspect", str(out), "--split", "val", "--compact", "--no-progress"]) == 0
    held = json.loads(capsys.readouterr().out)
    assert held["episodes"] == 1 and held["steps"] == 40  # the third success of the same rollouts
    from data_pipeline.tf_cpu import tfds

    builder = tfds.builder_from_directory(str(out / "bridge_dataset" / "1.0.0"))
    ids = {split: [int(e["episode_metadata"]["episode_id"]) for e in builder.as_dataset(split=split)]
           for split in ("train", "val")}
    assert ids == {"train": [0, 1], "val": [0]}  # numbered per split, not continued from train


def test_demos_bad_batch_size_is_exit_2(tmp_path, capsys):
    # A batch of 0 once looped for ever (no attempt ever counted).
    assert cli.main(["sim", "demos", "--task", "put_carrot_on_plate", "--episodes", "1", "--batch-size", "0",
                     "--out", str(tmp_path / "d"), "--no-progress"]) == 2
    assert "batch_size >= 1" in capsys.readouterr().err
