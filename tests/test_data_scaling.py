"""A miniature dataset-scaling run: two comparison budgets, two training steps each."""

import json
import os
import shutil

import numpy as np

from data_pipeline import shards
from data_pipeline.preferences import comparison_counts
from experiments import data_scaling
from test_verifier_report import make_prefs


def test_two_sizes_end_to_end(tmp_path, capsys):
    prefs = make_prefs(str(tmp_path / "prefs"), groups=16, seed=0)  # K=4: 6 comparisons per group, 96 in all
    heldout = make_prefs(str(tmp_path / "heldout"), groups=6, seed=1)
    out = str(tmp_path / "out")
    argv = ["--prefs", prefs, "--heldout", heldout, "--sizes", "20,1000", "--steps", "2", "--out", out,
            "--set", "model.decoder.num_layers=1", "--no-progress"]
    assert data_scaling.main(argv) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert [p["size"] for p in printed["points"]] == [20, 1000]
    with open(os.path.join(out, "data_scaling.json")) as f:
        result = json.load(f)
    small, big = result["points"]
    # The smallest prefix of the seeded order that reaches the budget; a budget beyond the data is capped.
    assert small["comparisons"] >= 20 and small["comparisons"] - 6 < 20 and small["groups"] == 4
    assert big["capped"] and big["comparisons"] == 96 and big["groups"] == 16
    for p in (small, big):
        assert 0.0 <= p["heldout"]["all"]["accuracy"] <= 1.0 and p["heldout"]["all"]["pairs"] == 36
        with open(os.path.join(p["run"], "config.json")) as f:
            assert json.load(f)["train"]["steps"] == 2
    # Subsets are nested: the small one's groups are the first groups of the big one.
    read = lambda size: [r for path in shards.shard_paths(os.path.join(out, f"prefs-{size}"))
                         for r in shards.read_records(path)]
    small_records, big_records = read(20), read(1000)
    assert big_records[:len(small_records)] == small_records
    groups = [shards.decode_group(r) for r in small_records]
    assert sum(comparison_counts(g["nrmse"], g["valid"])[0] for g in groups) == small["comparisons"]
    for name in ("data_scaling.png", "report.md", "config.json"):
        assert os.path.getsize(os.path.join(out, name)) > 0
    md = open(os.path.join(out, "report.md")).read()
    assert "| 1000 (capped) | 16 | 96 | 2 |" in md and "python -m experiments.data_scaling" in md

    # Rerunning the same command resumes: nothing is trained or measured again, the numbers are the same;
    # a subset shard damaged in place (its size kept) is written again, as the loader's error says.
    from damage import flip_middle_bytes

    subset_shard = shards.shard_paths(os.path.join(out, "prefs-20"))[0]
    intact = shards.file_sha256(subset_shard)
    flip_middle_bytes(subset_shard)
    mtimes = {p["run"]: os.path.getmtime(os.path.join(p["run"], "metrics.jsonl")) for p in result["points"]}
    assert data_scaling.main(argv) == 0
    assert shards.file_sha256(subset_shard) == intact
    assert capsys.readouterr().err.count("measured before") == 2
    with open(os.path.join(out, "data_scaling.json")) as f:
        again = json.load(f)
    assert again["points"] == result["points"]
    assert all(os.path.getmtime(os.path.join(r, "metrics.jsonl")) == t for r, t in mtimes.items())
    # Other training settings miss the saved points and reach the run's own check: refused.
    config = open(os.path.join(out, "config.json")).read()
    assert data_scaling.main(argv + ["--lr", "0.01"]) == 2
    assert "use a new --run" in capsys.readouterr().err
    assert open(os.path.join(out, "config.json")).read() == config  # still the measured run's
    # A saved point is used only for the same settings and while its verifier's last checkpoint is there.
    saved = os.path.join(out, "points", "1000.json")
    key = json.load(open(saved))["key"]
    assert data_scaling._finished_point(saved, key, big["run"]) == big
    assert data_scaling._finished_point(saved, {**key, "delta_threshold": 0.3}, big["run"]) is None
    shutil.rmtree(os.path.join(big["run"], "checkpoints", "2"))
    assert data_scaling._finished_point(saved, key, big["run"]) is None

    # The same OUT with other preferences would report the old verifiers as the new ones: refused.
    other = make_prefs(str(tmp_path / "other"), groups=16, seed=5)
    assert data_scaling.main([other if a == prefs else a for a in argv]) == 2
    assert "use a new --out" in capsys.readouterr().err
    assert open(os.path.join(out, "config.json")).read() == config


def test_bad_input_is_exit_2(tmp_path, capsys):
    prefs = make_prefs(str(tmp_path / "prefs"), groups=2)
    assert data_scaling.main(["--prefs", prefs, "--heldout", str(tmp_path / "none"), "--out", str(tmp_path / "o")]) == 2
    assert "--heldout folder" in capsys.readouterr().err
    assert data_scaling.main(["--prefs", prefs, "--heldout", prefs, "--sizes", "10,20", "--steps", "1,2,3",
                              "--out", str(tmp_path / "o")]) == 2
    assert "--steps" in capsys.readouterr().err
    assert data_scaling.main(["--prefs", prefs, "--heldout", prefs, "--sim-envs", "2",
                              "--out", str(tmp_path / "o")]) == 2
    assert "needs --policy" in capsys.readouterr().err
    assert data_scaling.main(["--prefs", prefs, "--heldout", prefs, "--heldout-groups", "-1",
                              "--out", str(tmp_path / "o")]) == 2
    assert "--heldout-groups must be >= 0" in capsys.readouterr().err
    # Held-out groups the verifier would train on: the same folder (or a copy of its shards).
    assert data_scaling.main(["--prefs", prefs, "--heldout", prefs, "--out", str(tmp_path / "o")]) == 2
    assert "is the training folder itself (--prefs)" in capsys.readouterr().err
    assert not np.any([os.path.exists(tmp_path / "o" / "data_scaling.json")])
