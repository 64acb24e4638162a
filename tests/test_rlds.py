"""The RLDS reader on datasets the tests write with tfds: good ones, odd ones, and every bad case."""

import dataclasses
import io
import os

import numpy as np
import pytest
from PIL import Image

from data_pipeline import rlds, stats as stats_lib
from data_pipeline.rlds import ReaderConfig, SkipCounter
from data_pipeline.rlds_writer import bridge_features, make_episode, write_rlds
from data_pipeline.summary import summarize
from experiments import cli
from rmjax.actions import BRIDGE_V2_STATS, normalize
from rmjax.errors import ConfigError, DataError


def episode(rng, length, size=(16, 16), instruction="put carrot on plate", episode_id=0, **overrides):
    """A random but well-formed episode; `overrides` replaces arrays (e.g. a NaN action)."""
    arrays = {
        "images": {"image_0": rng.integers(0, 255, size=(length, *size, 3), dtype=np.uint8)},
        "states": rng.normal(size=(length, 7)).astype(np.float32),
        "actions": np.concatenate([rng.normal(0, 0.01, size=(length, 6)), rng.integers(0, 2, (length, 1))],
                                  axis=1).astype(np.float32),
        "instruction": instruction,
    }
    arrays.update(overrides)
    return make_episode(episode_id=episode_id, **arrays)


def write(tmp_path_factory, name, episodes, features=None, split="train"):
    return write_rlds(str(tmp_path_factory.mktemp(name)), {split: episodes}, features or bridge_features((16, 16)))


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    """7 train episodes of lengths 1..7 (one of length 1), 2 val episodes, 16x16 images."""
    rng = np.random.default_rng(0)
    train = [episode(rng, n, instruction=f"task {n % 3}", episode_id=n) for n in range(1, 8)]
    val = [episode(rng, 3), episode(rng, 2)]
    path = write_rlds(str(tmp_path_factory.mktemp("good")), {"train": train, "val": val},
                      bridge_features((16, 16)))
    return path, train


def config(path, **kw):
    kw.setdefault("process_index", 0)
    kw.setdefault("process_count", 1)
    return ReaderConfig(data_dir=path, image_size=kw.pop("image_size", (8, 8)), **kw)


def test_tuples_equal_what_was_written(good):
    path, written = good
    tuples = list(rlds.iter_tuples(config(path, shuffle=False), BRIDGE_V2_STATS))
    assert len(tuples) == sum(range(1, 8))
    for tup in tuples:
        step = written[tup.episode_index]["steps"][tup.step]
        np.testing.assert_array_equal(tup.action, step["action"])
        np.testing.assert_array_equal(tup.state, step["observation"]["state"])
        np.testing.assert_allclose(tup.action_norm, normalize(step["action"][None], BRIDGE_V2_STATS)[0], rtol=1e-6)
        assert tup.instruction == step["language_instruction"]
        assert isinstance(tup.image, bytes)  # still encoded
        assert tup.pixels().shape == (8, 8, 3) and tup.pixels().dtype == np.uint8
    # Episode of length 1 is one tuple at step 0.
    assert [(t.episode_index, t.step) for t in tuples if t.episode_index == 0] == [(0, 0)]


def test_decoded_pixels_match_the_written_image(good, tmp_path_factory):
    rng = np.random.default_rng(5)
    smooth = np.tile(np.linspace(0, 255, 16, dtype=np.uint8)[None, :, None], (16, 1, 3))[None]
    path = write(tmp_path_factory, "smooth", [episode(rng, 1, images={"image_0": smooth})])
    tup = next(rlds.iter_tuples(config(path, image_size=(16, 16)), BRIDGE_V2_STATS))
    # JPEG is lossy: a smooth ramp survives within a few levels.
    assert np.abs(tup.pixels().astype(int) - smooth[0].astype(int)).mean() < 4


@pytest.mark.parametrize("count", [2, 3])
def test_processes_read_every_episode_exactly_once(good, count):
    path, written = good
    seen = []
    for index in range(count):
        cfg = config(path, process_index=index, process_count=count, seed=7)
        seen += [ep.index for ep in rlds.iter_episodes(cfg)]
    assert sorted(seen) == list(range(len(written)))


def test_shuffle_is_seeded_and_deterministic(good):
    path, _ = good
    order = lambda seed: [ep.index for ep in rlds.iter_episodes(config(path, seed=seed, shuffle_buffer=4))]
    assert order(1) == order(1)
    assert sorted(order(1)) == list(range(7))
    assert len({tuple(order(s)) for s in range(6)}) > 1
    assert [ep.index for ep in rlds.iter_episodes(config(path, shuffle=False))] == list(range(7))


def test_second_image_size_and_other_split(tmp_path_factory):
    rng = np.random.default_rng(1)
    path = write(tmp_path_factory, "wide", [episode(rng, 2, size=(24, 40))], bridge_features((24, 40)), split="val")
    summary = summarize(config(path, split="val"))
    assert summary["image_shape"] == [24, 40, 3] and summary["episodes"] == 1 and summary["steps"] == 2
    tup = next(rlds.iter_tuples(config(path, split="val", image_size=(10, 12)), BRIDGE_V2_STATS))
    assert tup.pixels().shape == (10, 12, 3)
    with pytest.raises(ConfigError, match="no split 'train'"):
        summarize(config(path, split="train"))


def test_optional_features_absent_and_truncated_episode(tmp_path_factory):
    rng = np.random.default_rng(2)
    features = bridge_features((16, 16), drop=("reward", "discount", "is_terminal"))
    path = write(tmp_path_factory, "minimal", [episode(rng, 3), make_episode(
        images={"image_0": rng.integers(0, 255, (2, 16, 16, 3), dtype=np.uint8)}, states=np.zeros((2, 7)),
        actions=np.zeros((2, 7)), instruction="x", truncated=True)], features)
    summary = summarize(config(path))
    assert summary["episodes"] == 2 and summary["truncated_episodes"] == 1 and summary["skipped_episodes"] == 0


def test_summary_statistics_equal_numpy(good):
    path, written = good
    summary = summarize(config(path))
    acts = np.concatenate([np.stack([s["action"] for s in ep["steps"]]) for ep in written]).astype(np.float64)
    assert summary["episodes"] == 7 and summary["steps"] == len(acts) and summary["instructions"] == 3
    for name, ref in (("q01", np.quantile(acts, 0.01, 0)), ("q99", np.quantile(acts, 0.99, 0)),
                      ("mean", acts.mean(0)), ("std", acts.std(0)), ("min", acts.min(0)), ("max", acts.max(0))):
        np.testing.assert_allclose(summary["action_stats"][name], ref, rtol=1e-12, atol=1e-12)


def test_stats_cache_reused_and_keyed_by_identity(good, tmp_path, monkeypatch, tmp_path_factory):
    path, _ = good
    first = stats_lib.load_or_compute_stats(config(path), str(tmp_path))
    assert len(list(tmp_path.glob("action_stats-*.json"))) == 1

    def fail(cfg):
        raise AssertionError("recomputed although the cache matches")

    monkeypatch.setattr(stats_lib, "compute_action_stats", fail)
    again = stats_lib.load_or_compute_stats(config(path, seed=99), str(tmp_path))  # order is not identity
    np.testing.assert_array_equal(again.q99, first.q99)
    monkeypatch.undo()
    other = write(tmp_path_factory, "other", [episode(np.random.default_rng(9), 4)])
    third = stats_lib.load_or_compute_stats(config(other), str(tmp_path))
    assert len(list(tmp_path.glob("action_stats-*.json"))) == 2
    assert not np.array_equal(third.q99, first.q99)


# ---- bad input -------------------------------------------------------------------------------------

def _bad_cases(tmp_path_factory):
    """name -> (dataset path, expected (episode, step, feature) or None for spec errors, message part)."""
    rng = np.random.default_rng(3)
    ok = lambda n=2: episode(rng, n)
    nan_action = np.zeros((3, 7), np.float32)
    nan_action[1, 4] = np.nan
    inf_state = np.zeros((2, 7), np.float32)
    inf_state[0, 2] = np.inf
    signed_gripper = np.zeros((3, 7), np.float32)
    signed_gripper[:, 6] = [1.0, 1.0, -1.0]  # the -1/+1 convention of other datasets
    cases = {
        "nan_action": ([ok(), episode(rng, 3, actions=nan_action), ok()], None, (1, 1, "action"), "non-finite"),
        "inf_state": ([ok(), ok(), episode(rng, 2, states=inf_state)], None, (2, 0, "observation/state"),
                      "non-finite"),
        "signed_gripper": ([ok(), episode(rng, 3, actions=signed_gripper)], None, (1, 2, "action"),
                           "outside Bridge's [0, 1]"),
        "empty_instruction": ([ok(), episode(rng, 2, instruction=["go", "  "])], None,
                              (1, 1, "language_instruction"), "empty instruction"),
        "empty_episode": ([ok(), make_episode(images={"image_0": np.zeros((0, 16, 16, 3), np.uint8)},
                                              states=np.zeros((0, 7)), actions=np.zeros((0, 7)), instruction="x")],
                          None, (1, None, "steps"), "empty episode"),
        "merged_episodes": ([dict(ok(4), steps=ok(2)["steps"] + ok(2)["steps"]), ok()], None, (0, 2, "is_first"),
                            "is_first inside"),
    }
    spec_cases = {
        # tfds cannot store steps of open shape, so a wrongly shaped action/state is a spec matter.
        "spec_action_6": (bridge_features((16, 16), action_shape=(6,)), "action", "does not match"),
        "spec_state_8": (bridge_features((16, 16), state_shape=(8,)), "observation/state", "does not match"),
        "missing_action": (bridge_features((16, 16), drop=("action",)), "action", "required feature missing"),
        "missing_state": (bridge_features((16, 16), drop=("observation/state",)), "observation/state",
                          "required feature missing"),
        "missing_instruction": (bridge_features((16, 16), drop=("language_instruction",)), "language_instruction",
                                "required feature missing"),
        "missing_is_last": (bridge_features((16, 16), drop=("is_last",)), "is_last", "required feature missing"),
        "missing_image": (bridge_features((16, 16), image_keys=("image_1",)), "observation/image_0",
                          "primary image missing"),
    }
    out = {}
    for name, (episodes, features, where, message) in cases.items():
        out[name] = (write(tmp_path_factory, name, episodes, features), where, message, len(episodes))
    for name, (features, feature, message) in spec_cases.items():
        eps = [make_episode(images={"image_1": np.zeros((1, 16, 16, 3), np.uint8)} if name == "missing_image"
                            else {"image_0": np.zeros((1, 16, 16, 3), np.uint8)},
                            states=np.zeros((1, 8 if name == "spec_state_8" else 7)), actions=np.zeros((1, 6 if name == "spec_action_6" else 7)),
                            instruction="x")]
        out[name] = (write(tmp_path_factory, name, eps, features), (None, None, feature), message, 1)
    return out


@pytest.fixture(scope="module")
def bad(tmp_path_factory):
    return _bad_cases(tmp_path_factory)


RECORD_CASES = ["nan_action", "inf_state", "signed_gripper", "empty_instruction", "empty_episode", "merged_episodes"]
SPEC_CASES = ["spec_action_6", "spec_state_8", "missing_action", "missing_state", "missing_instruction", "missing_is_last",
              "missing_image"]


@pytest.mark.parametrize("name", RECORD_CASES + SPEC_CASES)
def test_bad_case_stops_with_one_clear_line(bad, name, capsys):
    path, (ep, step, feature), message, _ = bad[name]
    assert cli.main(["data", "inspect", path, "--no-progress"]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    line = lines[0]
    assert line.startswith("rmjax: error: ") and message in line and f"feature={feature}" in line
    if ep is not None:
        assert "split=train" in line and f"episode={ep}" in line
    if step is not None:
        assert f"step={step} " in line


@pytest.mark.parametrize("name", RECORD_CASES)
def test_bad_case_skipped_and_counted(bad, name, capsys):
    path, (ep, step, feature), message, total = bad[name]
    assert cli.main(["data", "inspect", path, "--on-bad", "skip", "--no-progress", "--compact"]) == 0
    import json
    summary = json.loads(capsys.readouterr().out)
    assert summary["skipped_episodes"] == 1 and summary["episodes"] == total - 1
    assert sum(summary["skipped_reasons"].values()) == 1
    (reason,) = summary["skipped_reasons"]
    assert reason.startswith(feature)


@pytest.mark.parametrize("name", SPEC_CASES)
def test_spec_errors_stop_even_when_skipping(bad, name):
    path, (_, _, feature), message, _ = bad[name]
    with pytest.raises(DataError, match=message) as info:
        summarize(config(path, on_bad="skip"))
    assert info.value.feature == feature


def test_reader_raises_before_yielding_any_of_a_bad_episode(bad):
    path, _, _, _ = bad["nan_action"]
    got = []
    with pytest.raises(DataError):
        for tup in rlds.iter_tuples(config(path, shuffle=False), BRIDGE_V2_STATS):
            got.append(tup.episode_index)
    assert set(got) == {0}  # episode 0 is whole; nothing of episode 1 came out
    skips = SkipCounter()
    kept = [t.episode_index for t in rlds.iter_tuples(config(path, shuffle=False, on_bad="skip"), BRIDGE_V2_STATS,
                                                     skips)]
    assert sorted(set(kept)) == [0, 2] and skips.episodes == 1


def _edited_copy(tmp_path, name, edit):
    """Three good episodes written by tfds, then episode 1's record edited at the protobuf level
    (`edit(features)`), as another writer or a damaged copy could leave it."""
    import glob

    from data_pipeline.tf_cpu import tf

    rng = np.random.default_rng(3)
    path = write_rlds(str(tmp_path / name), {"train": [episode(rng, 3, episode_id=i) for i in range(3)]},
                      bridge_features((16, 16)))
    (tfrecord,) = glob.glob(f"{path}/*train.tfrecord*")
    records = [r.numpy() for r in tf.data.TFRecordDataset(tfrecord)]
    example = tf.train.Example.FromString(records[1])
    edit(example.features.feature)
    records[1] = example.SerializeToString()
    with tf.io.TFRecordWriter(tfrecord) as w:
        for r in records:
            w.write(r)
    return path, tfrecord


def _set_list(feature, values):
    kind = feature.WhichOneof("kind")
    getattr(feature, kind).ClearField("value")
    getattr(feature, kind).value.extend(values)


@pytest.mark.parametrize("name, edit, feature, message", [
    ("action_20_values", lambda f: _set_list(f["steps/action"], list(f["steps/action"].float_list.value)[:-1]),
     "action", "20 values for 3 steps x 7"),
    ("not_an_image", lambda f: _set_list(f["steps/observation/image_0"],
                                         [b"not a jpeg"] + list(f["steps/observation/image_0"].bytes_list.value)[1:]),
     "observation/image_0", "not a JPEG or PNG image"),
])
def test_malformed_record_names_its_episode_and_can_be_skipped(tmp_path, capsys, name, edit, feature, message):
    # Both once escaped as a TensorFlow traceback (exit 1), or passed every check until training.
    path, _ = _edited_copy(tmp_path, name, edit)
    assert cli.main(["data", "inspect", path, "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert message in err and "episode=1" in err and f"feature={feature}" in err
    assert cli.main(["data", "inspect", path, "--on-bad", "skip", "--no-progress", "--compact"]) == 0
    import json
    summary = json.loads(capsys.readouterr().out)
    assert summary["episodes"] == 2 and summary["skipped_episodes"] == 1


def test_truncated_file_is_a_clear_error(tmp_path, capsys):
    path, tfrecord = _edited_copy(tmp_path, "trunc", lambda f: None)
    with open(tfrecord, "r+b") as f:
        f.truncate(os.path.getsize(tfrecord) - 100)
    for on_bad in ("error", "skip"):
        assert cli.main(["data", "inspect", path, "--on-bad", on_bad, "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert "cannot read the records after episode 1" in err and "DataLossError" in err, err
        assert "function_node" not in err and "[Op:" not in err, err  # TensorFlow's graph wrapping, dropped


@pytest.mark.parametrize("kw, match", [({"on_bad": "ignore"}, "on_bad"), ({"image_size": (0, 8)}, "image_size"),
                                       ({"process_index": 2, "process_count": 2}, "process_index")])
def test_reader_config_is_validated(kw, match, tmp_path):
    with pytest.raises(ConfigError, match=match):
        dataclasses.replace(ReaderConfig(data_dir=str(tmp_path)), **kw)


def test_not_a_dataset_directory(tmp_path, capsys):
    assert cli.main(["data", "inspect", str(tmp_path)]) == 2
    assert "no tfds dataset" in capsys.readouterr().err


def test_batch_decoding_on_threads_equals_one_at_a_time():
    """decode_images (a thread pool) == decode_image per image, in order; a corrupt image among
    good ones raises DataError instead of leaving a hole in the batch."""
    from data_pipeline.images import decode_image, decode_images

    rng = np.random.default_rng(0)
    blobs = []
    for i in range(12):
        buf = io.BytesIO()
        Image.fromarray(rng.integers(0, 255, (40 + i, 48, 3), dtype=np.uint8)).save(buf, format="PNG")
        blobs.append(buf.getvalue())
    batch = decode_images(blobs, (32, 32))
    assert batch.shape == (12, 32, 32, 3)
    for i, blob in enumerate(blobs):
        np.testing.assert_array_equal(batch[i], decode_image(blob, (32, 32)))
    with pytest.raises(DataError, match="cannot decode image"):
        decode_images(blobs[:5] + [b"not an image"] + blobs[5:], (32, 32))
