"""LLaVA-1.5 import: numerical parity with transformers (fp32, <= 1e-4 relative), PEFT LoRA kept and
merged, sharded checkpoints, the run layout, continued training, and the errors (exit code 2).

The reference is a tiny random `LlavaForConditionalGeneration` built from a config (no download),
saved with `save_pretrained`; transformers and peft run on PyTorch (test-only dependencies).
"""

import functools
import json
import os
import shutil

import numpy as np
import pytest

torch = transformers = peft = tokenizers = None


@pytest.fixture(scope="module", autouse=True)
def hf_libraries():
    """The HF stack, imported when this module's tests run rather than at collection: every pytest
    worker collects every module, and these take ~6 s to import (tests/conftest.py keeps this module
    in one worker)."""
    global torch, transformers, peft, tokenizers
    torch, transformers, peft, tokenizers = (pytest.importorskip(m) for m in ("torch", "transformers", "peft",
                                                                              "tokenizers"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from flax import nnx  # noqa: E402

from experiments.cli import main  # noqa: E402
from rmjax import actions  # noqa: E402
from rmjax import config as config_lib  # noqa: E402
from rmjax.convert import llava  # noqa: E402
from rmjax.errors import ConfigError, DataError  # noqa: E402
from rmjax.models import verifier as V  # noqa: E402
from rmjax.models.lora import LoRAConfig  # noqa: E402
from rmjax.models.vit import preprocess_images  # noqa: E402
from rmjax.prompt import BEFORE_IMAGE, SUFFIX, full_sequence_ids  # noqa: E402

# As in llava-hf: the text vocabulary (600 ids; the tokenizer uses < 300 of them), then the image
# token, its first added id, then filler rows up to the embedding's 640. Actions count down from the
# image token: 344..599, text ids all, never the rows past them.
IMAGE_ID = 600
VOCAB = 640
INSTRUCTIONS = ["put the eggplant in the basket", "open the drawer"]
PROMPT_WORDS = ("USER: shows the current observation from the robot's wrist-mounted camera. The robot manipulation "
                "arm is attempting to put the eggplant in the basket open drawer. What action should the robot take "
                "to effectively accomplish the task? ASSISTANT: The robot should take the action USER: Please "
                "evaluate the quality of the robot action. ASSISTANT: The quality score of the robot action is")


def _rel(a, b):
    """max |a - b| / max |b|: relative error on the scale of the reference."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def _hf_config():
    vision = transformers.CLIPVisionConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=3,
                                           num_attention_heads=4, image_size=28, patch_size=7, projection_dim=16)
    text = transformers.LlamaConfig(vocab_size=VOCAB, hidden_size=64, intermediate_size=96, num_hidden_layers=2,
                                    num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=512,
                                    rope_theta=5000.0, rms_norm_eps=1e-6)
    return transformers.LlavaConfig(vision_config=vision, text_config=text, image_token_index=IMAGE_ID,
                                    projector_hidden_act="gelu", vision_feature_layer=-2,
                                    vision_feature_select_strategy="default")


def _randomize(module, seed):
    """Every parameter random at O(1/sqrt(fan_in)), norms around 1: HF's init leaves norms at exactly
    (1, 0) and weights at std 0.02, which would hide a mixed-up scale or bias."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in module.named_parameters():
            if "norm" in name or "layrnorm" in name:
                p.copy_((1.0 if name.endswith("weight") else 0.0) + 0.1 * torch.randn(p.shape, generator=g))
            elif p.ndim >= 2:
                p.copy_(torch.randn(p.shape, generator=g) / np.sqrt(np.prod(p.shape[1:])))
            else:
                p.copy_(0.1 * torch.randn(p.shape, generator=g))


def _tokenizer_json(path):
    """A small BPE tokenizer.json with LLaMA's special ids (<unk> 0, <s> 1, </s> 2), < 344 ids."""
    tk = tokenizers.Tokenizer(tokenizers.models.BPE(unk_token="<unk>"))
    tk.pre_tokenizer = tokenizers.pre_tokenizers.Metaspace()
    tk.decoder = tokenizers.decoders.Metaspace()
    trainer = tokenizers.trainers.BpeTrainer(vocab_size=300, special_tokens=["<unk>", "<s>", "</s>"])
    tk.train_from_iterator([PROMPT_WORDS] * 4, trainer)
    tk.save(str(path))


@pytest.fixture(scope="module")
def hf(tmp_path_factory):
    """(reference model, folder of its single-file save, folder of a sharded save, reward head (w, b))."""
    torch.manual_seed(0)
    model = transformers.LlavaForConditionalGeneration(_hf_config()).eval()
    _randomize(model, 0)
    root = tmp_path_factory.mktemp("llava")
    single, sharded = str(root / "single"), str(root / "sharded")
    model.save_pretrained(single)
    model.save_pretrained(sharded, max_shard_size="100KB")
    _tokenizer_json(os.path.join(single, "tokenizer.json"))
    head = torch.nn.Linear(64, 1)
    _randomize(head, 1)
    from safetensors.torch import save_file
    save_file({"score.weight": head.weight.detach().contiguous(), "score.bias": head.bias.detach().contiguous()},
              str(root / "head.safetensors"))
    return model, single, sharded, str(root / "head.safetensors"), head


def _convert(hf_dir, out, *extra):
    rc = main(["convert", "llava", "--hf-dir", hf_dir, "--out", str(out), "--quiet", *extra])
    assert rc == 0
    with open(os.path.join(out, "config.json")) as f:
        resolved = json.load(f)
    return resolved


def _load(run):
    """A converted run through the trainer's own loader (`rmjax.train.load_trained`)."""
    from experiments.verifier_cli import verifier_task
    from rmjax.train import TrainConfig, load_trained

    with open(os.path.join(run, "config.json")) as f:
        resolved = json.load(f)
    cfg = V.VerifierConfig.from_dict(resolved["model"])
    train_cfg = config_lib.from_dict(TrainConfig, resolved["train"])
    return load_trained(verifier_task(cfg, train_cfg.seed), train_cfg, run)[0], cfg


def _hf_ids(prompt, row, tokens, n_image):
    ids = full_sequence_ids(prompt, row, tokens, image_id=IMAGE_ID)
    at = int(np.flatnonzero(ids == IMAGE_ID)[0])
    return np.concatenate([ids[:at], [IMAGE_ID] * n_image, ids[at + 1:]])  # the processor's image expansion


def _hf_last_hidden(model, ids, pixels_nhwc):
    with torch.no_grad():
        out = model.model(input_ids=torch.as_tensor(ids[None]),
                          pixel_values=torch.as_tensor(np.asarray(pixels_nhwc).transpose(0, 3, 1, 2).copy()))
    return out.last_hidden_state[0, -1].numpy()


# Our model's calls, compiled: one program each, where eager calls compile every op on its own.
_rewards = nnx.jit(lambda m, im, p, a: m(im, p, a))


@functools.partial(nnx.jit, static_argnames="at")
def _hidden(model, pixels, ids, at):
    img = model.projector(model.vit(pixels))[0]
    emb = model.decoder.embed(ids)
    x = jnp.concatenate([emb[:at], img.astype(emb.dtype), emb[at:]])[None]
    t = x.shape[1]
    return model.decoder(x, jnp.arange(t)[None], jnp.ones((1, t), bool))[0, -1]


def _our_last_hidden(model, prompt, row, tokens, pixels_nhwc):
    """Our model on the same pixels (preprocessing bypassed) and the same sequence, no cache."""
    ids = full_sequence_ids(prompt, row, tokens, image_id=-1)
    at = int(np.flatnonzero(ids == -1)[0])
    return np.asarray(_hidden(model, jnp.asarray(pixels_nhwc), jnp.asarray(np.delete(ids, at)), at=at))


def _inputs(cfg, seed=0, k=3):
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, (len(INSTRUCTIONS), 28, 28, 3), dtype=np.uint8)
    raw = rng.uniform(actions.BRIDGE_V2_STATS.q01, actions.BRIDGE_V2_STATS.q99, (len(INSTRUCTIONS), k, 7))
    tokens = actions.encode(raw, cfg.vocab_size).astype(np.int32)
    prompt = V.prompt_builder(cfg.tokenizer, cfg.vocab_size)(INSTRUCTIONS)
    return images, prompt, tokens


def _check_parity(reference, model, cfg, head=None):
    """Last-token hidden states on random pixels, and rewards through the verifier's own cached path
    (uint8 images, our preprocessing, padded prompts), against the transformers forward."""
    images, prompt, tokens = _inputs(cfg)
    n_image = cfg.vit.num_tokens
    pixels = np.random.default_rng(1).normal(size=(1, 28, 28, 3)).astype(np.float32)
    ours = _our_last_hidden(model, prompt, 0, tokens[0, 0], pixels)
    theirs = _hf_last_hidden(reference, _hf_ids(prompt, 0, tokens[0, 0], n_image), pixels)
    assert _rel(ours, theirs) <= 1e-4
    rewards = np.asarray(_rewards(model, images, prompt, tokens))
    expected = np.zeros_like(rewards)
    pix = np.asarray(preprocess_images(images, 28))
    for g in range(len(INSTRUCTIONS)):
        for k in range(tokens.shape[1]):
            h = _hf_last_hidden(reference, _hf_ids(prompt, g, tokens[g, k], n_image), pix[g:g + 1])
            if head is None:
                expected[g, k] = h @ np.asarray(model.head.kernel[...])[:, 0] + float(model.head.bias[...][0])
            else:
                with torch.no_grad():
                    expected[g, k] = float(head(torch.as_tensor(h))[0])
    assert _rel(rewards, expected) <= 1e-4, (rewards, expected)
    return rewards


# ---------------------------------------------------------------------------------------------
# Parity


def test_parity_single_file_with_tokenizer_and_head(hf, tmp_path):
    reference, single, _, head_file, head = hf
    resolved = _convert(single, tmp_path / "run", "--reward-head", head_file)
    assert resolved["converted_from"]["image_token_id"] == IMAGE_ID and resolved["preset"] is None
    model, cfg = _load(str(tmp_path / "run"))
    # The checkpoint's tokenizer.json is copied into the run, and is what the prompt uses.
    assert cfg.tokenizer == str(tmp_path / "run" / "tokenizer" / "tokenizer.json")
    fast = transformers.PreTrainedTokenizerFast(tokenizer_file=os.path.join(single, "tokenizer.json"))
    builder = V.prompt_builder(cfg.tokenizer, cfg.vocab_size)
    assert list(builder.suffix_ids) == fast.encode(SUFFIX, add_special_tokens=False)
    assert list(builder.head_ids) == [1] + fast.encode(BEFORE_IMAGE, add_special_tokens=False)
    assert cfg.vit.select_layer == -2 and cfg.vit.num_used_layers == 2 and cfg.vit.select_feature == "patch"
    assert (cfg.decoder.num_kv_heads, cfg.decoder.rope_theta, cfg.decoder.rms_eps) == (2, 5000.0, 1e-6)
    _check_parity(reference, model, cfg, head=head)


def test_parity_sharded_and_byte_tokenizer(hf, tmp_path):
    reference, _, sharded, _, _ = hf
    assert os.path.exists(os.path.join(sharded, "model.safetensors.index.json"))
    assert len([f for f in os.listdir(sharded) if f.endswith(".safetensors")]) > 1
    _convert(sharded, tmp_path / "run", "--tokenizer", "byte", "--seed", "3")
    # Loading for inference reads only the weights: with every chunk of the optimizer half's arrays
    # (Adam's moments, twice the weights) garbage in the step's zarr layout, the model still loads
    # and matches. The arrays' .zarray headers stay: they are the checkpoint's metadata.
    state_dir = tmp_path / "run" / "checkpoints" / "0" / "state"
    chunks = [c for p in state_dir.iterdir() if p.name.startswith("1.") for c in p.iterdir()
              if not c.name.startswith(".")]
    assert len(chunks) > 10
    for c in chunks:
        c.write_bytes(b"not a zarr chunk")
    model, cfg = _load(str(tmp_path / "run"))
    assert cfg.tokenizer == "byte" and cfg.lora is None
    _check_parity(reference, model, cfg)


@pytest.fixture(scope="module")
def adapter(hf, tmp_path_factory):
    """A PEFT LoRA adapter on the language model's q and v projections, with non-zero B."""
    reference, *_ = hf
    base = transformers.LlavaForConditionalGeneration(_hf_config()).eval()
    base.load_state_dict(reference.state_dict())
    cfg = peft.LoraConfig(r=4, lora_alpha=8, target_modules=r".*language_model.*\.(q_proj|v_proj)", lora_dropout=0.0)
    model = peft.get_peft_model(base, cfg).eval()
    g = torch.Generator().manual_seed(5)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if "lora_" in name:
                p.copy_(torch.randn(p.shape, generator=g) * 0.3)
    folder = str(tmp_path_factory.mktemp("adapter"))
    model.save_pretrained(folder)
    return model, folder


@pytest.mark.parametrize("mode", ["keep", "merge"])
def test_parity_with_peft_lora(hf, adapter, tmp_path, mode):
    _, single, _, _, _ = hf
    peft_model, folder = adapter
    _convert(single, tmp_path / "run", "--lora-adapter", folder, "--lora-mode", mode)
    model, cfg = _load(str(tmp_path / "run"))
    if mode == "keep":
        assert cfg.lora == LoRAConfig(rank=4, alpha=8.0, targets=("q", "v"))
    else:
        assert cfg.lora is None
    _check_parity(peft_model.base_model.model, model, cfg)


def test_fresh_lora_computes_the_base_function(hf, tmp_path):
    reference, single, _, _, _ = hf
    _convert(single, tmp_path / "run", "--lora-rank", "8", "--lora-targets", "q,k,down")
    model, cfg = _load(str(tmp_path / "run"))
    assert cfg.lora == LoRAConfig(rank=8, alpha=16.0, targets=("q", "k", "down"))
    assert float(jnp.abs(model.decoder.layers[0].attn.q.lora_a[...]).max()) > 0
    _check_parity(reference, model, cfg)


# ---------------------------------------------------------------------------------------------
# The run: scorer, continued training, train flags


def test_verifier_scorer_and_continued_training(hf, tmp_path, capsys):
    from experiments.closed_loop import verifier_scorer
    from experiments.verifier_cli import verifier_task
    from rmjax.train import TrainConfig, fit, resolved

    _, single, _, _, _ = hf
    run = str(tmp_path / "run")
    summary = json.loads(_capture_convert(single, run, "--tokenizer", "byte", "--lora-rank", "4"))
    model, cfg = _load(run)
    # The summary's flags rebuild this model config from a preset, as `rmjax verifier train` would.
    from experiments.verifier_cli import split_overrides

    _, model_items = split_overrides(summary["train_overrides"])
    rebuilt = config_lib.apply_overrides(V.verifier_preset(summary["train_preset"]), model_items)
    assert rebuilt == cfg

    images, prompt, tokens = _inputs(cfg, k=4)
    raw = actions.decode(tokens[:1], cfg.vocab_size)
    score = verifier_scorer(run, actions.BRIDGE_V2_STATS, INSTRUCTIONS[0])
    got = np.asarray(jax.jit(score)({"image": images[:1]}, None, raw))  # jitted, as the selectors call it
    want = np.asarray(_rewards(model, images[:1], V.prompt_builder(cfg.tokenizer, cfg.vocab_size)(INSTRUCTIONS[:1]),
                               actions.encode(raw, cfg.vocab_size)))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    # Its weights as the arguments of an outer jit (as `run_task` passes them), not its constants.
    from rmjax.models.bound import as_arguments, bounds_of

    (bound,) = bounds_of(score)
    passed = jax.jit(lambda w, obs, raw: as_arguments([bound], w, score, obs, None, raw))
    np.testing.assert_allclose(np.asarray(passed([bound.leaves], {"image": images[:1]}, raw)), want, rtol=1e-5, atol=1e-6)

    # Continued training: a new run starts from the converted weights (`rmjax verifier train --init RUN`).
    assert summary["continue_training"].startswith(f"rmjax verifier train --init {run} ")
    new = tmp_path / "train"
    train_cfg = TrainConfig(steps=2, groups_per_batch=2, log_every=1, checkpoint_every=1, async_checkpoints=False)

    class Batches:
        def __init__(self):
            self.i = 0

        def __next__(self):
            self.i += 1
            rng = np.random.default_rng(self.i)
            return {"image": images, "instruction": np.asarray(INSTRUCTIONS), "action_tokens": tokens,
                    "nrmse": rng.uniform(0, 1, tokens.shape[:2]).astype(np.float32),
                    "valid": np.ones(tokens.shape[:2], bool)}

        def get_state(self):
            return str(self.i).encode()

        def set_state(self, state):
            self.i = int(state)

    last = fit(verifier_task(cfg, 0), train_cfg, str(new), resolved(train_cfg, model=cfg), Batches, progress=False,
               devices=jax.devices()[:1], init_from=run)
    assert last["step"] == 2 and np.isfinite(last["loss"])
    trained, _ = _load_with(str(new), cfg, train_cfg)
    # Only the adapters and the head moved (LoRA run); the converted base weights are as imported.
    np.testing.assert_array_equal(np.asarray(trained.decoder.layers[0].attn.q.base.kernel[...]),
                                  np.asarray(model.decoder.layers[0].attn.q.base.kernel[...]))
    assert not np.array_equal(np.asarray(trained.head.kernel[...]), np.asarray(model.head.kernel[...]))

    # Another adapter rank cannot be restored: refused, naming an adapter, before the new run is written.
    from test_verifier_report import make_prefs

    prefs, refused = make_prefs(str(tmp_path / "prefs"), groups=2), tmp_path / "rank8"
    assert main(["verifier", "train", "--init", run, "--prefs", prefs, "--run", str(refused),
                 "--set", "model.lora.rank=8"]) == 2
    err = capsys.readouterr().err
    assert "lora_a" in err and "--lora-rank R" in err and not refused.exists(), err
    # The check falls back past a newest step whose metadata cannot be read, as the restore does.
    shutil.copytree(os.path.join(run, "checkpoints", "0"), os.path.join(run, "checkpoints", "7"))
    with open(os.path.join(run, "checkpoints", "7", "state", "_METADATA"), "w") as f:
        f.write("{not json")
    assert main(["verifier", "train", "--init", run, "--prefs", prefs, "--run", str(refused),
                 "--set", "model.lora.rank=8"]) == 2
    assert "lora_a" in capsys.readouterr().err and not refused.exists()
    shutil.rmtree(os.path.join(run, "checkpoints", "7"))
    # A started run resumes from its own checkpoints: --init's may be gone by then (freed disk).
    init, started = str(tmp_path / "init_copy"), str(tmp_path / "started")
    shutil.copytree(run, init)
    argv = ["verifier", "train", "--init", init, "--prefs", prefs, "--run", started, "--no-progress",
            "--set", "steps=1", "--set", "groups_per_batch=8", "--set", "async_checkpoints=false"]
    assert main(argv) == 0
    shutil.rmtree(os.path.join(init, "checkpoints"))
    assert main(argv) == 0, capsys.readouterr().err


def _load_with(run, cfg, train_cfg):
    from experiments.verifier_cli import verifier_task
    from rmjax.train import load_trained

    return load_trained(verifier_task(cfg, train_cfg.seed), train_cfg, run)[0], cfg


def _capture_convert(hf_dir, out, *extra):
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["convert", "llava", "--hf-dir", hf_dir, "--out", out, "--quiet", *extra]) == 0
    return buf.getvalue().strip().splitlines()[-1]


def test_optimizer_state_matches_a_fresh_one():
    """The converter writes a zero optimizer state: check that is what optax/nnx start from."""
    from rmjax.models.lora import trainable_filter
    from rmjax.train import TrainConfig, make_optimizer

    cfg = V.verifier_preset("tiny", lora=LoRAConfig(4, 8.0))
    model = V.build_verifier(cfg)
    opt = nnx.Optimizer(model, make_optimizer(TrainConfig()), wrt=trainable_filter(cfg.lora))
    for leaf in jax.tree.leaves(nnx.state(opt)):
        assert not np.any(np.asarray(leaf))


# ---------------------------------------------------------------------------------------------
# Image preprocessing from preprocessor_config.json


def test_preprocessing_follows_the_image_processor(hf, tmp_path):
    _, single, _, _, _ = hf
    folder = tmp_path / "ckpt"
    shutil.copytree(single, folder)
    proc = transformers.CLIPImageProcessor(size={"shortest_edge": 32}, crop_size={"height": 28, "width": 28},
                                           do_pad=True)
    proc.save_pretrained(str(folder))
    cfg, _ = llava.verifier_config(str(folder))
    assert (cfg.vit.resize_shortest, cfg.vit.pad_to_square, cfg.vit.image_size) == (32, True, 28)
    # LLaVA-1.5's recipe on a non-square image: pad to square, resize shortest side, centre-crop.
    rng = np.random.default_rng(0)
    smooth = np.cumsum(rng.integers(-8, 9, (2, 40, 52, 3)), axis=2)  # smooth rows: resampling differs little
    images = np.clip(128 + smooth, 0, 255).astype(np.uint8)
    ref = transformers.LlavaImageProcessorPil(size={"shortest_edge": 32}, crop_size={"height": 28, "width": 28},
                                              do_pad=True)
    theirs = np.stack([np.asarray(ref(im, return_tensors="np")["pixel_values"][0]).transpose(1, 2, 0)
                       for im in images])
    ours = np.asarray(cfg.vit.preprocess(images))
    assert ours.shape == theirs.shape == (2, 28, 28, 3)
    # PIL's bicubic and jax's differ slightly (not bit-identical): close on average, bounded at worst.
    assert np.mean(np.abs(ours - theirs)) < 0.03 and np.max(np.abs(ours - theirs)) < 0.3


def test_no_preprocessor_config_means_llava_pad_recipe(hf):
    _, single, _, _, _ = hf
    cfg, _ = llava.verifier_config(single)
    assert cfg.vit.pad_to_square and cfg.vit.resize_shortest is None


# ---------------------------------------------------------------------------------------------
# Errors: one line naming what and where, exit code 2


def _cli_error(capsys, hf_dir, out, *extra):
    rc = main(["convert", "llava", "--hf-dir", str(hf_dir), "--out", str(out), "--quiet", *extra])
    err = capsys.readouterr().err
    assert rc == 2, err
    return err


def test_missing_shard(hf, tmp_path, capsys):
    _, _, sharded, _, _ = hf
    folder = tmp_path / "ckpt"
    shutil.copytree(sharded, folder)
    with open(folder / "model.safetensors.index.json") as f:
        shard = sorted(set(json.load(f)["weight_map"].values()))[1]
    os.remove(folder / shard)
    with pytest.raises(DataError, match=f"shard '{shard}'.*missing"):
        llava.convert(str(folder), str(tmp_path / "run"))
    assert shard in _cli_error(capsys, folder, tmp_path / "run2")
    assert not os.path.exists(tmp_path / "run" / "checkpoints")


def test_shape_mismatch_names_tensor_and_both_shapes(hf, tmp_path, capsys):
    _, single, _, _, _ = hf
    folder = tmp_path / "ckpt"
    shutil.copytree(single, folder)
    with open(folder / "config.json") as f:
        hf_cfg = json.load(f)
    hf_cfg["text_config"]["intermediate_size"] = 80
    with open(folder / "config.json", "w") as f:
        json.dump(hf_cfg, f)
    with pytest.raises(ConfigError, match=r"language_model\.model\.layers\.0\.mlp\.(down|gate|up)_proj\.weight.*"
                                          r"shape \[\d+, \d+\].*needs \[\d+, \d+\]"):
        llava.convert(str(folder), str(tmp_path / "run"))
    err = _cli_error(capsys, folder, tmp_path / "run2")
    assert "[96, 64]" in err or "[64, 96]" in err
    assert "[80, 64]" in err or "[64, 80]" in err


def test_unknown_architecture(hf, tmp_path, capsys):
    _, single, _, _, _ = hf
    folder = tmp_path / "ckpt"
    shutil.copytree(single, folder)
    with open(folder / "config.json") as f:
        hf_cfg = json.load(f)
    hf_cfg.update(architectures=["Qwen2VLForConditionalGeneration"], model_type="qwen2_vl")
    with open(folder / "config.json", "w") as f:
        json.dump(hf_cfg, f)
    with pytest.raises(ConfigError, match="unknown architecture"):
        llava.convert(str(folder), str(tmp_path / "run"))
    assert "unknown architecture" in _cli_error(capsys, folder, tmp_path / "run2")


def test_refuses_unknown_tensors_and_existing_runs(hf, tmp_path, capsys):
    _, single, _, _, _ = hf
    folder = tmp_path / "ckpt"
    shutil.copytree(single, folder)
    from safetensors.numpy import load_file, save_file
    tensors = load_file(str(folder / "model.safetensors"))
    tensors["image_newline"] = np.zeros((64,), np.float32)  # a LLaVA-NeXT tensor
    save_file(tensors, str(folder / "model.safetensors"))
    assert "image_newline" in _cli_error(capsys, folder, tmp_path / "run")
    _convert(single, tmp_path / "ok", "--tokenizer", "byte")
    assert "already holds a run" in _cli_error(capsys, single, tmp_path / "ok")
    assert "is not a folder" in _cli_error(capsys, os.path.join(single, "model.safetensors"), tmp_path / "file")
    # A converted run is not yet a trained verifier: the report says how to train it.
    from rmjax.train import read_run_config

    with pytest.raises(ConfigError, match="converted checkpoint, not yet trained .* verifier train --init"):
        read_run_config(str(tmp_path / "ok"), needs=("model", "train", "loader"))


def test_a_reward_head_npz_that_is_not_one_is_a_data_error(tmp_path):
    """Text saved as .npz, and an .npz of Python objects (which numpy will not unpickle): DataErrors
    naming the file (they were numpy tracebacks), beside a good one that loads."""
    from rmjax.convert.llava import load_reward_head
    from rmjax.errors import DataError

    (tmp_path / "text.npz").write_text("garbage")
    np.savez(tmp_path / "objects.npz", weight=np.array([{"w": 1}], dtype=object))
    for name in ("text.npz", "objects.npz"):
        with pytest.raises(DataError, match=f"{name}: not a readable .npz of arrays"):
            load_reward_head(str(tmp_path / name), 4)
    np.savez(tmp_path / "good.npz", weight=np.ones((1, 4), np.float32))
    assert load_reward_head(str(tmp_path / "good.npz"), 4)[0].shape == (4, 1)


# ---------------------------------------------------------------------------------------------
# A real LLaVA-1.5 config (llava-hf/llava-1.5-7b-hf, transformers 4.36 spelling: only what differs
# from the CLIP / LLaMA defaults is written)

LLAVA_15_7B = {
    "architectures": ["LlavaForConditionalGeneration"], "image_token_index": 32000, "model_type": "llava",
    "pad_token_id": 32001, "projector_hidden_act": "gelu", "tie_word_embeddings": False, "torch_dtype": "float16",
    "text_config": {"architectures": ["LlamaForCausalLM"], "max_position_embeddings": 4096, "model_type": "llama",
                    "rms_norm_eps": 1e-05, "torch_dtype": "float16", "vocab_size": 32064},
    "vision_config": {"hidden_size": 1024, "image_size": 336, "intermediate_size": 4096,
                      "model_type": "clip_vision_model", "num_attention_heads": 16, "num_hidden_layers": 24,
                      "patch_size": 14, "projection_dim": 768, "vocab_size": 32000},
    "vision_feature_layer": -2, "vision_feature_select_strategy": "default", "vocab_size": 32064}
LLAVA_15_PREPROCESSOR = {
    "crop_size": {"height": 336, "width": 336}, "do_center_crop": True, "do_convert_rgb": True, "do_normalize": True,
    "do_rescale": True, "do_resize": True, "image_mean": [0.48145466, 0.4578275, 0.40821073],
    "image_processor_type": "CLIPImageProcessor", "image_std": [0.26862954, 0.26130258, 0.27577711],
    "processor_class": "LlavaProcessor", "resample": 3, "rescale_factor": 0.00392156862745098,
    "size": {"shortest_edge": 336}}


def test_llava_15_7b_config_is_our_preset(tmp_path):
    with open(tmp_path / "config.json", "w") as f:
        json.dump(LLAVA_15_7B, f)
    with open(tmp_path / "preprocessor_config.json", "w") as f:
        json.dump(LLAVA_15_PREPROCESSOR, f)
    cfg, _ = llava.verifier_config(str(tmp_path), tokenizer="byte", dtype="bfloat16",
                                   lora=LoRAConfig(rank=512, alpha=128.0))
    preset = V.verifier_preset("llava-7b")
    import dataclasses
    # The HF processor resizes and centre-crops without padding (LLaVA's own code pads): kept as configured.
    assert cfg.vit == dataclasses.replace(preset.vit, pad_to_square=False)
    assert cfg.decoder == dataclasses.replace(preset.decoder, vocab_size=32064)
    # Actions on LLaMA's last 256 text ids, as the preset's and OpenVLA's: not on rows 32000..32063
    # (<image>, <pad> and untrained filler), where bins 1..64 would all look alike.
    assert cfg.action_vocab == 32000 and cfg.vocab_size == preset.vocab_size == 32000
    ids = actions.encode(np.array([[-1.0] * 6 + [0.0], [1.0] * 6 + [1.0]]) * 0.05, cfg.vocab_size)
    assert ids.min() >= 32000 - 256 and ids.max() < 32000
    assert cfg.lora == preset.lora and cfg.dtype == preset.dtype
    # The converted model's structure builds abstractly (7B, nothing allocated).
    assert V.count_params(V.abstract_verifier(cfg)) > 6e9


def test_bfloat16_weights(hf, tmp_path):
    """`--param-dtype bfloat16`: each tensor is cast once, straight into bf16, and restores as such."""
    _, single, _, _, _ = hf
    _convert(single, tmp_path / "run", "--tokenizer", "byte", "--param-dtype", "bfloat16")
    model, cfg = _load(str(tmp_path / "run"))
    kernel = model.decoder.layers[1].mlp.down.kernel[...]
    assert cfg.param_dtype == "bfloat16" and kernel.dtype == jnp.bfloat16
    from safetensors.numpy import load_file
    ref = load_file(os.path.join(single, "model.safetensors"))["language_model.model.layers.1.mlp.down_proj.weight"]
    np.testing.assert_array_equal(np.asarray(kernel), ref.T.astype(jnp.bfloat16))


def test_verifier_train_takes_exactly_one_of_config_and_init(tmp_path, capsys):
    argv = ["verifier", "train", "--prefs", str(tmp_path), "--run", str(tmp_path / "r")]
    assert main(argv) == 2 and "exactly one of --config" in capsys.readouterr().err
    assert main(argv + ["--config", "tiny", "--init", str(tmp_path)]) == 2
    assert main(argv + ["--init", str(tmp_path / "missing")]) == 2 and "has no config.json" in capsys.readouterr().err


def test_verifier_train_refuses_bad_runs_folders_and_values_before_writing(tmp_path, capsys):
    """`--init` of a folder that is not a verifier run (a base policy's config), a missing --prefs or
    --eval-prefs folder (the message names the flag) and a non-finite --set value are exit 2 naming
    what, and --run is not created."""
    run = tmp_path / "r"
    policy = tmp_path / "policy"
    policy.mkdir()
    (policy / "config.json").write_text('{"policy": {}, "train": {}, "data": {}}')
    argv = ["verifier", "train", "--prefs", str(tmp_path / "no_prefs"), "--run", str(run)]
    assert main(argv + ["--init", str(policy)]) == 2 and "a verifier run" in capsys.readouterr().err
    assert main(argv + ["--config", "tiny"]) == 2 and "--prefs: preference folder" in capsys.readouterr().err
    assert main(argv + ["--config", "tiny", "--set", "optim.lr=nan"]) == 2
    assert "optim.lr=nan: expected a finite number" in capsys.readouterr().err
    # Unknown keys are named as typed, with the valid ones listed the same way.
    assert main(argv + ["--config", "tiny", "--set", "model.decoder.foo=1"]) == 2
    assert "--set model.decoder.foo: unknown key; valid keys are: model.decoder.vocab_size" in capsys.readouterr().err
    from test_verifier_report import make_prefs

    good = make_prefs(str(tmp_path / "prefs"), groups=2)
    assert main(["verifier", "train", "--prefs", good, "--eval-prefs", str(tmp_path / "no_eval"), "--run", str(run),
                 "--config", "tiny"]) == 2
    assert "--eval-prefs: preference folder" in capsys.readouterr().err
    assert not run.exists()


def test_an_os_error_on_a_path_given_is_exit_2_naming_it(tmp_path, capsys, monkeypatch):
    """A path the user gave that cannot be written (here a folder asked for under a plain file)
    is one `rmjax: error:` line naming it, exit 2, not a traceback."""
    from experiments import verifier_cli

    (tmp_path / "f").write_text("x")
    monkeypatch.setattr(verifier_cli, "_cmd_train", lambda args: os.makedirs(os.path.join(args.run, "sub")))
    assert main(["verifier", "train", "--config", "tiny", "--prefs", "p", "--run", str(tmp_path / "f")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("rmjax: error: Not a directory") and str(tmp_path / "f") in err[0]
