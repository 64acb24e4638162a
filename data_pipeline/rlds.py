"""Reading Bridge-format RLDS episodes with tensorflow-datasets into validated `(s, a*, I)` tuples.

The flow is: `open_builder` (a tfds dataset directory) -> `validate_schema` (against the Bridge
schema, before any record is read) -> `iter_episodes` (this process's slice, deterministically
shuffled, each episode checked as a whole) -> `iter_tuples` (one `StepTuple` per step, actions
normalized with the dataset's statistics).

Decisions on real-data quirks (each has a test):
- `episode_metadata/has_image_*` is ignored: the debug set has it False on real pixels.
- An episode whose last step lacks `is_last` is accepted as truncated and counted (the debug set
  cuts episodes to 10 steps). `is_first` anywhere but step 0, or `is_last` before the last step,
  means two episodes were merged: bad.
- Optional features (`language_embedding`, other cameras, `reward`, metadata) may be absent.
- Any image size is accepted; the consumer's `image_size` decides the output resolution.
- An episode of length 1 is a valid episode with one tuple; an episode of length 0 is bad.
- Bad records (non-finite action/state, a step list of the wrong length, an image that is neither
  JPEG nor PNG, empty instruction, empty episode, merged episodes) stop the run (`on_bad="error"`)
  or skip the whole episode and count it (`on_bad="skip"`). A schema problem (a required feature
  missing, or an action/state spec other than (7,)) concerns every episode, and a file that cannot
  be read (truncated, missing) every episode after the damage: both always stop the run.
"""

from __future__ import annotations

import collections
import dataclasses
import glob
import os
import re
from typing import Any, Iterator

import numpy as np

from rmjax.actions import ACTION_DIM, NUM_NORMALIZED, ActionStats, normalize
from rmjax.errors import ConfigError, DataError
from data_pipeline.images import decode_image
from data_pipeline.shards import slice_bounds
from data_pipeline.tf_cpu import tf, tfds


ON_BAD_CHOICES = ("error", "skip")
# Step features the reader needs: name -> (expected shape, kind).
REQUIRED_STEP_FEATURES = {
    "observation/state": ((ACTION_DIM,), "tensor"),
    "action": ((ACTION_DIM,), "tensor"),
    "language_instruction": ((), "text"),
    "is_first": ((), "scalar"),
    "is_last": ((), "scalar"),
}
_MAX_EPISODE_LEN = 1 << 20
_IMAGE_SIGNATURES = (b"\xff\xd8\xff", b"\x89PNG\r\n\x1a\n")  # JPEG, PNG


@dataclasses.dataclass(frozen=True)
class ReaderConfig:
    """What to read and how. Validated on construction; saved with every run that uses it."""

    data_dir: str
    split: str = "train"
    image_key: str = "image_0"
    image_size: tuple[int, int] = (224, 224)  # (H, W) of decoded images
    on_bad: str = "error"
    shuffle: bool = True
    seed: int = 0
    shuffle_buffer: int = 256  # episodes held for the seeded shuffle
    process_index: int | None = None  # None: jax.process_index()
    process_count: int | None = None  # None: jax.process_count()

    def __post_init__(self):
        if self.on_bad not in ON_BAD_CHOICES:
            raise ConfigError(f"on_bad must be one of {ON_BAD_CHOICES}, got {self.on_bad!r}")
        size = tuple(int(s) for s in self.image_size)
        if len(size) != 2 or min(size) < 1:
            raise ConfigError(f"image_size must be (H, W) with H, W >= 1, got {self.image_size!r}")
        object.__setattr__(self, "image_size", size)
        if self.shuffle_buffer < 1:
            raise ConfigError(f"shuffle_buffer must be >= 1, got {self.shuffle_buffer}")
        if (self.process_index is None) != (self.process_count is None):
            raise ConfigError("process_index and process_count must be given together")
        if self.process_count is not None and not 0 <= self.process_index < self.process_count:
            raise ConfigError(f"process_index {self.process_index} is outside 0..{self.process_count - 1}")

    def processes(self) -> tuple[int, int]:
        """(index, count) of this reader among all processes reading the split."""
        if self.process_count is not None:
            return self.process_index, self.process_count
        import jax  # deferred: only multi-process runs need it here

        return jax.process_index(), jax.process_count()


@dataclasses.dataclass(frozen=True)
class Schema:
    """What `validate_schema` found: the parts of the feature spec the reader relies on."""

    image_key: str
    image_keys: tuple[str, ...]  # every camera present, primary first
    image_shape: tuple[int | None, ...]
    optional_present: tuple[str, ...]


@dataclasses.dataclass
class Episode:
    """One validated episode, steps stacked. T >= 1."""

    index: int  # position in the split, 0-based, stable across processes and shuffles
    images: np.ndarray  # object [T] of encoded bytes (primary camera)
    states: np.ndarray  # float32 [T, 7]
    actions: np.ndarray  # float32 [T, 7]
    instructions: list[str]  # [T]
    truncated: bool  # the last step is not marked is_last

    def __len__(self) -> int:
        return len(self.actions)


@dataclasses.dataclass
class StepTuple:
    """One `(s_t, a*_t, I)` tuple. The image stays encoded until `pixels()` is called."""

    image: bytes = dataclasses.field(repr=False)
    image_size: tuple[int, int]
    state: np.ndarray  # float32 [7]
    action: np.ndarray  # float32 [7], raw
    action_norm: np.ndarray  # float32 [7], OpenVLA-normalized
    instruction: str
    episode_index: int
    step: int

    def pixels(self) -> np.ndarray:
        """uint8 `[H, W, 3]` at `image_size`."""
        return decode_image(self.image, self.image_size)


class SkipCounter:
    """Episodes skipped under `on_bad="skip"`, counted by reason."""

    def __init__(self):
        self.episodes = 0
        self.reasons: collections.Counter[str] = collections.Counter()
        self.examples: dict[str, str] = {}  # reason -> first full message, for the report

    def add(self, err: DataError):
        self.episodes += 1
        self.reasons[err.reason] += 1
        self.examples.setdefault(err.reason, str(err))


def resolve_dataset_dir(data_dir: str) -> str:
    """The tfds version folder (holding dataset_info.json) at or below `data_dir`.

    Accepts the version folder itself, the dataset folder above it, or the data_dir above that,
    as long as exactly one dataset version lies there.
    """
    path = os.path.abspath(os.path.expanduser(data_dir))
    if not os.path.isdir(path):
        raise ConfigError(f"dataset directory {data_dir!r} " + ("is a file, not a folder" if os.path.exists(path)
                                                                   else "does not exist"))
    if os.path.isfile(os.path.join(path, "dataset_info.json")):
        return path
    found = sorted(os.path.dirname(p) for pattern in ("*/dataset_info.json", "*/*/dataset_info.json")
                   for p in glob.glob(os.path.join(path, pattern)))
    if len(found) == 1:
        return found[0]
    if not found:
        raise ConfigError(f"{data_dir!r} holds no tfds dataset (no dataset_info.json in it or two levels "
                          f"below); pass a folder like .../bridge_dataset/1.0.0")
    raise ConfigError(f"{data_dir!r} holds {len(found)} datasets; pass one of: {', '.join(found)}")


def open_builder(data_dir: str):
    """The tfds builder of a dataset directory (see `resolve_dataset_dir` for what it accepts)."""
    path = resolve_dataset_dir(data_dir)
    try:
        return tfds.builder_from_directory(path)
    except Exception as e:  # tfds raises a variety of types for unreadable metadata
        raise ConfigError(f"cannot open tfds dataset at {path!r}: {e}") from e


def _flatten(features, prefix: str = "") -> dict[str, Any]:
    out = {}
    for name, feat in features.items():
        key = f"{prefix}{name}"
        if isinstance(feat, tfds.features.FeaturesDict):
            out.update(_flatten(feat, key + "/"))
        else:
            out[key] = feat
    return out


def require_split(builder, split: str, source=None) -> None:
    """ConfigError naming the splits there are, when the dataset has no `split`."""
    if split not in builder.info.splits:
        raise ConfigError(f"dataset {source or builder.data_dir}: no split {split!r}; it has "
                          f"{sorted(builder.info.splits)}")


def validate_schema(builder, image_key: str = "image_0", split: str | None = None) -> Schema:
    """Check the feature spec against the Bridge schema before reading a record."""
    source = builder.data_dir
    if split is not None:
        require_split(builder, split)
    features = builder.info.features
    if "steps" not in features or not isinstance(features["steps"], tfds.features.Dataset):
        raise DataError("the dataset has no 'steps' sequence; this is not RLDS", source=source, feature="steps")
    steps = _flatten(features["steps"].feature)
    for name, (shape, kind) in REQUIRED_STEP_FEATURES.items():
        if name not in steps:
            raise DataError("required feature missing from the dataset's spec", source=source, feature=name)
        feat = steps[name]
        if kind == "text":
            if not isinstance(feat, tfds.features.Text):
                raise DataError(f"expected a Text feature, found {type(feat).__name__}", source=source, feature=name)
            continue
        got = tuple(feat.shape)
        if got != shape:
            raise DataError(f"spec shape {got} does not match the Bridge schema's {shape}", source=source, feature=name)
    image_name = f"observation/{image_key}"
    if image_name not in steps:
        cameras = sorted(k for k, v in steps.items() if isinstance(v, tfds.features.Image))
        raise DataError(f"primary image missing (image key {image_key!r}); images in the spec: {cameras}",
                        source=source, feature=image_name)
    image = steps[image_name]
    if not isinstance(image, tfds.features.Image) or image.shape[-1] != 3:
        raise DataError(f"expected an RGB Image feature, found {image!r}", source=source, feature=image_name)
    others = sorted(k.split("/", 1)[1] for k, v in steps.items()
                    if k.startswith("observation/") and isinstance(v, tfds.features.Image) and k != image_name)
    optional = tuple(n for n in ("language_embedding", "reward", "discount", "is_terminal") if n in steps)
    return Schema(image_key=image_key, image_keys=(image_key, *others), image_shape=tuple(image.shape),
                  optional_present=optional)


# Keys of a stacked episode -> the step features they are parsed from (plus "image", the primary camera).
_STEP_FIELDS = {"state": "observation/state", "action": "action", "instruction": "language_instruction",
                "is_first": "is_first", "is_last": "is_last"}


def _tf_episodes(builder, cfg: ReaderConfig, schema: Schema, slice_index: int, slice_count: int):
    """tf.data of `(episode index, {field: [T, ...]})` for this process's slice of the split.

    Records are parsed with `tf.io.parse_single_example` against the dataset's own tfds example
    spec rather than through `builder.as_dataset`, whose per-episode nested step datasets cost
    about 200 ms an episode; parsing the flat record stacks the steps in well under 1 ms.
    """
    if builder.info.file_format is not None and builder.info.file_format.value != "tfrecord":
        raise ConfigError(f"dataset {cfg.data_dir}: file format {builder.info.file_format.value!r} is not "
                          f"supported yet (only tfrecord)")
    info = builder.info.splits[cfg.split]
    start, stop = slice_bounds(info.num_examples, slice_index, slice_count)
    pieces, offset = [], 0
    for name, length in zip(info.filenames, info.shard_lengths):
        lo, hi = max(start, offset), min(stop, offset + length)
        if lo < hi:
            records = tf.data.TFRecordDataset(os.path.join(builder.data_dir, name)).skip(lo - offset).take(hi - lo)
            pieces.append(tf.data.Dataset.zip(tf.data.Dataset.range(lo, hi), records))
        offset += length
    if cfg.shuffle and len(pieces) > 1:  # shard order varies with the seed; episodes are shuffled later
        pieces = [pieces[i] for i in np.random.default_rng(cfg.seed).permutation(len(pieces))]
    if not pieces:
        return tf.data.Dataset.range(0).map(lambda i: (i, {}))
    ds = pieces[0]
    for piece in pieces[1:]:
        ds = ds.concatenate(piece)
    all_specs = builder.info.features.tf_example_spec
    fields = {**_STEP_FIELDS, "image": f"observation/{schema.image_key}"}
    # Parsed as flat lists, not [T, 7]: a record with a wrong number of values would otherwise fail
    # inside tf.data, for the whole read; `_check_episode` then reports it for its episode.
    spec = {f"steps/{name}": tf.io.FixedLenSequenceFeature((), all_specs[f"steps/{name}"].dtype, allow_missing=True)
            for name in fields.values()}

    def parse(index, record):
        parsed = tf.io.parse_single_example(record, spec)
        return index, {key: parsed[f"steps/{name}"] for key, name in fields.items()}

    return ds.map(parse, num_parallel_calls=tf.data.AUTOTUNE, deterministic=True).prefetch(tf.data.AUTOTUNE)


def _check_episode(steps: dict, index: int, cfg: ReaderConfig, source: str) -> Episode:
    """Validate one stacked episode; raise DataError naming the first problem found."""
    where = dict(source=source, split=cfg.split, episode=index)
    n = len(steps["is_first"])
    if n == 0:
        raise DataError("empty episode (0 steps)", feature="steps", **where)
    per_step = {"state": ACTION_DIM, "action": ACTION_DIM}  # values per step; 1 for the others
    for key, value in steps.items():
        if len(value) != n * per_step.get(key, 1):  # every step field is stored as its own flat list
            feature = _STEP_FIELDS.get(key, f"observation/{cfg.image_key}")
            unit = f" x {per_step[key]}" if key in per_step else ""
            raise DataError(f"{len(value)} values for {n} steps{unit}", feature=feature, **where)
    arrays = {}
    for name, key in (("observation/state", "state"), ("action", "action")):
        value = np.asarray(steps[key]).reshape(n, ACTION_DIM)
        bad = ~np.isfinite(value)
        if bad.any():
            t, d = map(int, np.argwhere(bad)[0])
            raise DataError(f"non-finite value ({value[t, d]}) at dim {d}", feature=name, step=t, **where)
        arrays[key] = value.astype(np.float32, copy=False)
    gripper = arrays["action"][:, NUM_NORMALIZED]  # the last dim
    outside = (gripper < 0.0) | (gripper > 1.0)
    if outside.any():
        # Bridge's gripper action is in [0, 1] (1 open); data in -1/+1 or 0..255 would pass every
        # other check and silently skew NRMSE (a gripper range of 1), the tokens and the majority vote.
        t = int(np.argmax(outside))
        raise DataError(f"gripper outside Bridge's [0, 1] (1 open): {gripper[t]:g} at dim {NUM_NORMALIZED}; "
                        f"convert the dataset's gripper convention first", feature="action", step=t, **where)
    for t, image in enumerate(steps["image"]):
        # The bytes are decoded later, by the loader; a record that is no image at all is found here,
        # where it can be skipped, from its first bytes (a full decode here would decode every frame twice).
        if not bytes(image[:8]).startswith(_IMAGE_SIGNATURES):
            raise DataError(f"not a JPEG or PNG image ({len(image)} bytes, starting {bytes(image[:4])!r})",
                            feature=f"observation/{cfg.image_key}", step=t, **where)
    instructions = [s.decode("utf-8", errors="replace").strip() for s in steps["instruction"]]
    for t, text in enumerate(instructions):
        if not text:
            raise DataError("empty instruction", feature="language_instruction", step=t, **where)
    is_first, is_last = np.asarray(steps["is_first"], bool), np.asarray(steps["is_last"], bool)
    if not is_first[0]:
        raise DataError("first step is not marked is_first", feature="is_first", step=0, **where)
    if is_first[1:].any():
        t = int(np.argmax(is_first[1:])) + 1
        raise DataError("is_first inside the episode (merged episodes?)", feature="is_first", step=t, **where)
    if is_last[:-1].any():
        t = int(np.argmax(is_last[:-1]))
        raise DataError("is_last before the final step (merged episodes?)", feature="is_last", step=t, **where)
    return Episode(index=index, images=np.asarray(steps["image"], dtype=object), states=arrays["state"],
                   actions=arrays["action"], instructions=instructions, truncated=not bool(is_last[-1]))


def seeded_shuffle(items: Iterator, buffer: int, seed: list[int]) -> Iterator:
    """A shuffle buffer driven by numpy's seeded generator, so the order depends on the seed alone
    (works on endless streams too: the final flush is then never reached)."""
    rng = np.random.default_rng(seed)
    pool = []
    for item in items:
        if len(pool) < buffer:
            pool.append(item)
            continue
        j = int(rng.integers(buffer))
        yield pool[j]
        pool[j] = item
    for j in rng.permutation(len(pool)):
        yield pool[j]


def iter_episodes(cfg: ReaderConfig, skips: SkipCounter | None = None,
                  schema: Schema | None = None) -> Iterator[Episode]:
    """This process's episodes of `cfg.split`, validated, in a seeded order.

    Processes take disjoint, contiguous slices of the split (`slice_bounds`), so all of them
    together read every episode exactly once. Bad episodes raise `DataError` or, with
    `on_bad="skip"`, are counted in `skips` and left out whole.
    """
    builder = open_builder(cfg.data_dir)
    schema = schema or validate_schema(builder, cfg.image_key, cfg.split)
    index, count = cfg.processes()
    source = cfg.data_dir

    def records():
        it, ep_index = _tf_episodes(builder, cfg, schema, index, count).as_numpy_iterator(), None
        while True:
            try:
                ep_index, steps = next(it)
            except StopIteration:
                return
            except tf.errors.OpError as e:  # a damaged or missing file: nothing after it can be read
                after = "the start of the slice" if ep_index is None else f"episode {int(ep_index)}"
                raise DataError(f"cannot read the records after {after} ({type(e).__name__}: "
                                f"{_op_message(e)}); re-download or re-export the dataset",
                                source=source, split=cfg.split) from None
            yield ep_index, steps

    def checked():
        for ep_index, steps in records():
            try:
                yield _check_episode(steps, int(ep_index), cfg, source)
            except DataError as err:
                if cfg.on_bad == "error":
                    raise
                if skips is not None:
                    skips.add(err)

    episodes = checked()
    if cfg.shuffle:
        # Each process shuffles its own slice; the seed is shared, the stream differs per slice.
        episodes = seeded_shuffle(episodes, cfg.shuffle_buffer, [cfg.seed, index])
    yield from episodes


def episode_tuples(ep: Episode, stats: ActionStats, image_size: tuple[int, int]) -> Iterator[StepTuple]:
    """The `StepTuple`s of one episode, in step order."""
    norm = normalize(ep.actions, stats).astype(np.float32)
    for t in range(len(ep)):
        yield StepTuple(image=ep.images[t], image_size=image_size, state=ep.states[t], action=ep.actions[t],
                        action_norm=norm[t], instruction=ep.instructions[t], episode_index=ep.index, step=t)


def iter_tuples(cfg: ReaderConfig, stats: ActionStats, skips: SkipCounter | None = None) -> Iterator[StepTuple]:
    """This process's `(s, a*, I)` tuples, episode by episode (steps of one episode stay together)."""
    for ep in iter_episodes(cfg, skips):
        yield from episode_tuples(ep, stats, cfg.image_size)


def whole_split(cfg: ReaderConfig) -> ReaderConfig:
    """The same reader over the whole split in file order: for statistics and summaries, which
    every process must compute over the same data, not over its own slice."""
    return dataclasses.replace(cfg, shuffle=False, process_index=0, process_count=1)


def _op_message(error) -> str:
    """A TensorFlow op error's first line without the graph-function name and op tag it is wrapped
    in (`{{function_node ...}} corrupted record at 12 [Op:IteratorGetNext] name: `)."""
    line = error.message.splitlines()[0] if error.message else ""
    line = re.sub(r"\{\{function_node [^}]*\}\}\s*", "", line)
    return re.sub(r"\s*\[Op:[^\]]*\].*$", "", line)[:200]
