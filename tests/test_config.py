"""Config: presets, YAML round trip, override parsing and every error message."""

import os

import re

import pytest

from ecot_jax.config import (MODEL_PRESETS, PRESETS, Config, ConfigError, apply_override, load_config,
                             preset_config)


@pytest.mark.parametrize("name", list(PRESETS))
def test_presets_round_trip(name):
    cfg = preset_config(name)
    assert Config.from_yaml(cfg.to_yaml()) == cfg
    assert cfg.preset == name and cfg.model.preset == name


def test_round_trip_after_overrides(tmp_path):
    cfg = load_config(overrides=["train.steps=7", "recipe.buckets=[16, 48]", "data.path=/x/y",
                                 "eval.tasks=[a, b]", "train.mesh.fsdp=2", "train.learning_rate=3e-4"])
    p = tmp_path / "c.yaml"
    p.write_text(cfg.to_yaml())
    again = load_config(yaml_file=str(p))
    assert again == cfg
    assert again.recipe.buckets == (16, 48) and again.eval.tasks == ("a", "b")
    assert again.train.learning_rate == pytest.approx(3e-4) and isinstance(again.train.learning_rate, float)


def test_override_types():
    c = preset_config("tiny")
    assert apply_override(c, "train.steps=12").train.steps == 12
    assert apply_override(c, "train.learning_rate=1").train.learning_rate == 1.0
    assert apply_override(c, "train.tensorboard=false").train.tensorboard is False
    assert apply_override(c, "sim.suite=libero90").sim.suite == "libero90"
    assert apply_override(c, "sim.suite=123").sim.suite == "123"  # strings from the CLI stay strings
    assert apply_override(c, "data.path=None").data.path is None
    assert apply_override(c, "data.path=null").data.path is None
    assert apply_override(c, "recipe.buckets=32,64").recipe.buckets == (32, 64)
    assert apply_override(c, "eval.tasks=[]").eval.tasks == ()
    small = apply_override(c, "model.preset=small")
    assert small.model.width == MODEL_PRESETS["small"]["width"]


@pytest.mark.parametrize("override,needle", [
    ("no.such.key=1", ["no.such.key", "nearest valid key"]),
    ("train.stepz=3", ["train.stepz", "train.steps"]),
    ("train.steps=abc", ["train.steps", "expected int", "abc"]),
    ("train.steps=1.5", ["train.steps", "expected int"]),
    ("train.tensorboard=maybe", ["train.tensorboard", "expected bool"]),
    ("train.learning_rate=fast", ["train.learning_rate", "expected float"]),
    ("sim.split=None", ["sim.split", "expected str"]),
    ("recipe.buckets=[a, b]", ["recipe.buckets", "expected int"]),
    ("train=3", ["train", "section"]),
    ("train.steps", ["key=value"]),
    ("model.preset=huge", ["model.preset", "tiny"]),
])
def test_override_errors(override, needle):
    with pytest.raises(ConfigError) as e:
        apply_override(preset_config("tiny"), override)
    for n in needle:
        assert n in str(e.value)


def test_yaml_errors(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("train:\n  stepz: 3\n")
    with pytest.raises(ConfigError, match="train.steps"):
        load_config(yaml_file=str(p))
    p.write_text("train:\n  steps: many\n")
    with pytest.raises(ConfigError, match="expected int"):
        load_config(yaml_file=str(p))
    with pytest.raises(ConfigError, match="not found"):
        load_config(yaml_file=str(tmp_path / "missing.yaml"))
    with pytest.raises(ConfigError, match="unknown preset"):
        preset_config("gigantic")


def test_partial_yaml_applies_on_preset(tmp_path):
    p = tmp_path / "part.yaml"
    p.write_text("preset: tiny\nmodel:\n  preset: small\ntrain:\n  steps: 5\n")
    cfg = load_config(yaml_file=str(p))
    assert cfg.train.steps == 5 and cfg.model.width == MODEL_PRESETS["small"]["width"]
    assert cfg.train.batch_size == preset_config("tiny").train.batch_size


@pytest.mark.parametrize("override,needle", [
    ("train.learning_rate=-1", "train.learning_rate=-1.0 must be > 0"),
    ("train.batch_size=0", "train.batch_size=0 must be >= 1"),
    ("train.grad_accum=0", "train.grad_accum=0 must be >= 1"),
    ("train.warmup_steps=-1", "train.warmup_steps=-1 must be >= 0"),
    ("train.end_lr_fraction=1.5", "train.end_lr_fraction=1.5 must lie in [0, 1]"),
    ("tokenizer.vq_holdout=1", "tokenizer.vq_holdout=1.0 must lie in [0, 1)"),
    ("sim.expert_labels=noisy", "valid: executed, clean"),
    ("sim.split=standrd", "(nearest: standard)"),
    ("eval.split=standard,perturbed", "'perturbed' is not a split; valid: standard, perturb, perturb_distractors, all"),
    ("sim.physics_dt=0.03", "into whole substeps"),
    ("sim.control_hz=0", "sim.control_hz=0 must be >= 1"),
    ("sim.image_size=100", "multiple of model.patch=8"),
    ("eval.temperature=-0.5", "eval.temperature=-0.5 must be >= 0"),
    ("train.weight_decay=nan", "train.weight_decay=nan must be a finite number"),
    ("train.grad_clip=inf", "train.grad_clip=inf must be a finite number"),
    ("tokenizer.vq_codes=100000", "tokenizer.vq_codes=100000 must be <= 4096"),
    ("model.patch=0", "model.patch=0 must be >= 1"),
    ("model.dtype=float7", "model.dtype='float7' is not valid; valid: auto, float32, bfloat16, float16"),
    ("model.param_dtype=int8", "model.param_dtype='int8' is not valid"),
    ("model.remat=most", "model.remat='most' is not valid; valid: none, full"),
    ("model.attention=flash", "model.attention='flash' is not valid"),
    ("model.stem=resnet", "valid: patch, conv"),
    ("model.heads=3", "model.width=64 is not divisible by model.heads=3"),
    ("model.kv_heads=3", "model.heads=4 is not divisible by model.kv_heads=3"),
    ("model.heads=64", "must be even (rotary positions"),
    ("model.vit_heads=3", "model.vit_width=64 is not divisible by model.vit_heads=3"),
    ("model.stem=conv;model.patch=1", "must be a power of 2"),
    ("model.attention=cudnn;model.dtype=float32", "model.attention=cudnn needs model.dtype=bfloat16"),
    ("recipe.cotrain_prob=1.5", "recipe.cotrain_prob=1.5 must lie in [0, 1]"),
    ("recipe.think_max=10", "recipe.think_max=10 must be >= recipe.think_min=50"),
    ("recipe.reasoning_steps=-1", "recipe.reasoning_steps=-1 must be >= 0"),
    ("recipe.max_len=8", "recipe.max_len=8 must be >= 11 (room for a prompt and the 7 action tokens)"),
    ("train.mesh.data=0", "train.mesh.data=0: mesh sizes must be positive or -1"),
    ("train.mesh.fsdp=-1", "at most one of data/fsdp/tensor may be -1"),
])
def test_out_of_range_values_are_named(override, needle):
    """load_config checks every value up front: a bad --set fails before any work starts."""
    from ecot_jax.config import load_config

    with pytest.raises(ConfigError) as e:
        load_config(overrides=override.split(";"))
    assert needle in str(e.value)
    load_config(overrides=["sim.physics_dt=0.01", "sim.image_size=32", "train.mesh.fsdp=-1", "train.mesh.data=1"])  # valid ones pass


def test_eval_splits_parse():
    from ecot_jax.config import SPLITS, load_config, parse_splits

    assert parse_splits("all") == SPLITS and parse_splits("perturb") == ("perturb",)
    assert parse_splits(" perturb_distractors, standard,perturb_distractors") == ("perturb_distractors", "standard")
    assert load_config(overrides=["eval.split=standard,perturb"]).eval.split == "standard,perturb"


def test_demonstration_settings_name_their_own_cache():
    from ecot_jax.config import load_config
    from ecot_jax.data.default import DEFAULT_DATA_VERSION, default_dataset_dir

    cfg = load_config()
    base = default_dataset_dir(cfg)
    # the generator's version is in the name: a cache an older generator wrote is not taken for it
    assert os.path.basename(base) == f"core_d{cfg.data.demos_per_task}_img64_seed0_standard_g{DEFAULT_DATA_VERSION}"
    names = {base}
    for ov in ("sim.physics_dt=0.01", "sim.max_steps=600", "sim.action_pos_scale=0.1", "sim.expert_noise=0.1"):
        names.add(default_dataset_dir(load_config(overrides=[ov])))
    assert len(names) == 5
    assert default_dataset_dir(load_config(overrides=["train.steps=7"])) == base  # training keys do not
    # short evaluation episodes keep the default demonstrations (generated with the default limit)
    assert default_dataset_dir(load_config(overrides=["sim.max_steps=40"])) == base
    from ecot_jax.data.default import _generation_cfg

    assert _generation_cfg(load_config(overrides=["sim.max_steps=40"])).sim.max_steps == 400
    assert _generation_cfg(load_config(overrides=["sim.max_steps=600"])).sim.max_steps == 600


def test_bad_config_files_are_named(tmp_path):
    from ecot_jax.config import load_config

    for text, needle in (("preset: 5\n", "unknown preset 5"), ("preset: [a]\n", "unknown preset ['a']"),
                         ("model: {preset: [a]}\n", "unknown model preset ['a']")):
        f = tmp_path / "c.yaml"
        f.write_text(text)
        with pytest.raises(ConfigError, match=re.escape(needle)):
            load_config(yaml_file=str(f))
    with pytest.raises(ConfigError, match="is a directory"):
        load_config(yaml_file=str(tmp_path))
    (tmp_path / "b.yaml").write_bytes(b"train:\n  steps: \xff\xfe\n")
    with pytest.raises(ConfigError, match="not UTF-8"):
        load_config(yaml_file=str(tmp_path / "b.yaml"))


def test_train_refuses_a_bad_config_before_any_work(tmp_path, monkeypatch):
    """What the config alone decides (here: a mesh that the devices cannot fill, sizes that do
    not divide) is refused before the default dataset is built or the run directory written."""
    from ecot_jax import train as T
    from ecot_jax.errors import UserError

    def no_data(*a, **k):
        raise AssertionError("the default dataset was built before the config was checked")

    monkeypatch.setattr(T, "ensure_default_dataset", no_data)
    out = tmp_path / "run"
    for sets, needle in [(["train.mesh.data=3"], "train.mesh: data*fsdp*tensor = 3"),
                         (["train.batch_size=6", "train.grad_accum=4"], "train.batch_size=6 (x1 for vla) must be "
                                                                         "divisible")]:
        with pytest.raises(UserError, match=re.escape(needle)):
            T.train(load_config(overrides=sets + ["recipe.name=vla", f"out={out}"]))
        assert not out.exists()
    assert T.main(["--recipe", "vla", "--out", str(out), "--set", "model.dtype=float7"]) == 2
    assert not out.exists()
