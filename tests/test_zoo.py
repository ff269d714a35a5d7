"""Zoo resolution of pre-trained checkpoints (every branch) and hyperparameters per env id."""

import shutil
import warnings

import pytest
import yaml
from envs import DotEnv

from vmbrl3_sb3 import VMBRL3
from vmbrl3_sb3.common.checkpoint import load_pretrained
from vmbrl3_sb3.common.zoo import (
    hyperparams,
    hyperparams_table,
    locate,
    registry,
    resolve_pretrained,
    sha256_of,
    zoo_arguments,
)


@pytest.fixture
def zoo(tmp_path, monkeypatch, tiny_checkpoint):
    """A zoo folder with one shipped checkpoint, a URL-only one and a broken one; an empty cache."""
    folder = tmp_path / "zoo"
    (folder / "pretrained").mkdir(parents=True)
    shutil.copy(tiny_checkpoint, folder / "pretrained" / "tiny.safetensors")
    remote = tmp_path / "remote" / "remote.safetensors"
    remote.parent.mkdir()
    shutil.copy(tiny_checkpoint, remote)
    sha = sha256_of(tiny_checkpoint)
    entries = {
        "tiny-shipped": {"file": "tiny.safetensors", "sha256": sha, "size": "tiny",
                         "commands": ["vmbrl3 pretrain --size tiny ..."]},
        "tiny-remote": {"file": "remote.safetensors", "sha256": sha, "size": "tiny", "url": remote.as_uri()},
        "tiny-bad-sha": {"file": "tiny.safetensors", "sha256": "0" * 64, "size": "tiny",
                         "commands": ["vmbrl3 pretrain --size tiny --out bad"]},
        "tiny-missing": {"file": "nowhere.safetensors", "sha256": sha, "size": "tiny",
                         "commands": ["vmbrl3 collect metaworld --out data", "vmbrl3 pretrain --data data"]},
    }
    (folder / "pretrained.yml").write_text(yaml.safe_dump(entries))
    shutil.copy("zoo_configs/vmbrl3.yml", folder / "vmbrl3.yml")
    monkeypatch.setenv("VMBRL3_ZOO", str(folder))
    monkeypatch.setenv("VMBRL3_HOME", str(tmp_path / "cache"))
    return folder


def test_shipped_then_cache_then_url(zoo, tmp_path):
    assert resolve_pretrained("tiny-shipped") == zoo / "pretrained" / "tiny.safetensors"
    cached = tmp_path / "cache" / "pretrained" / "tiny.safetensors"
    cached.parent.mkdir(parents=True)
    shutil.copy(zoo / "pretrained" / "tiny.safetensors", cached)
    assert resolve_pretrained("tiny-shipped") == cached  # the cache comes first
    assert locate("tiny-remote") is None
    downloaded = resolve_pretrained("tiny-remote")  # file:// URL, into the cache, sha checked
    assert downloaded == tmp_path / "cache" / "pretrained" / "remote.safetensors" and downloaded.is_file()
    assert locate("tiny-remote") == downloaded


def test_unknown_missing_and_bad_sha_are_clear_errors(zoo):
    with pytest.raises(ValueError, match="the zoo knows: tiny-bad-sha, tiny-missing, tiny-remote, tiny-shipped"):
        resolve_pretrained("tiny-shiped")
    with pytest.raises(FileNotFoundError, match="vmbrl3 collect metaworld --out data"):
        resolve_pretrained("tiny-missing")
    with pytest.raises(ValueError, match="refusing to load"):
        resolve_pretrained("tiny-bad-sha")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        resolve_pretrained("nothing/here.safetensors")


def test_agent_loads_by_name_and_checks_the_config(zoo):
    model = VMBRL3(DotEnv(), size="tiny", pretrained="tiny-shipped", learning_starts=100, batch_size=4,
                   batch_length=16, pretrain_gradient_steps=1, mae_batch_size=16, buffer_size=3000,
                   encoder_warmup_steps=0, encoder_lr_warmup=0)
    assert model.frozen
    model.learn(110)
    assert model._n_updates >= 1
    with pytest.raises(ValueError, match="does not fit this agent"):
        VMBRL3(DotEnv(), size="tiny", encoder="mae", pretrained="tiny-shipped")


#: What the zoo resolved to before its ``default`` block (18 repeats of the signature's defaults) went (5e8683c), but
#: for the ``small`` checkpoints, chosen since by the checkpoint probes (benchmarks/results/probe_checkpoints_*.json):
#: dmc-small for DMC, metaworld-varied-small for Meta-world.
ZOO_BEFORE = {
    "default": {"size": "small", "variant": "vmbrl3", "encoder": "conv_mae", "learning_rate": 3e-4, "actor_lr": 8e-5,
                "critic_lr": 8e-5, "buffer_size": 1_000_000, "learning_starts": 1000, "batch_size": 16,
                "batch_length": 50, "train_freq": 5, "gradient_steps": 1, "gamma": 0.99, "lambda_": 0.95,
                "imagination_horizon": 15, "kl_balance": 0.8, "free_nats": 1.0, "freeze_pretrained": True},
    "dmc": {"pretrained": {"tiny": "metaworld-tiny", "small": "dmc-small"}, "concat_embed": True,
            "use_continuation": False, "actor_dist": "trunc_normal"},
    "metaworld": {"pretrained": {"tiny": "metaworld-tiny", "small": "metaworld-varied-small"}, "concat_embed": False,
                  "use_continuation": False, "actor_dist": "trunc_normal"},
}


@pytest.mark.parametrize("env_id, group", [("DMC-cheetah-run", "dmc"), ("MW-drawer-open", "metaworld"),
                                           ("tests.envs:DotEnv", None)])
@pytest.mark.parametrize("size", [None, "tiny"])
def test_the_zoo_resolves_the_values_it_did(env_id, group, size):
    explicit = {} if size is None else {"size": size}
    before = {**ZOO_BEFORE["default"], **ZOO_BEFORE.get(group, {}), **explicit}
    if isinstance(before.get("pretrained"), dict):
        before["pretrained"] = before["pretrained"][before["size"]]
    before.setdefault("pretrained", None)
    if before["pretrained"] is None:
        before["variant"] = "scratch"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        now = {**VMBRL3.defaults(), **zoo_arguments(env_id, explicit, VMBRL3.defaults())}
    assert {key: now[key] for key in before} == before


def test_the_zoo_holds_only_what_differs_from_the_signature():
    defaults = VMBRL3.defaults()
    for key, entry in hyperparams_table().items():
        same = {k: v for k, v in entry.items() if k in defaults and defaults[k] == v}
        assert same == {}, f"zoo_configs/vmbrl3.yml {key}: {same} repeat VMBRL3's defaults"
    assert hyperparams("MW-drawer-open")["concat_embed"] is False
    assert "concat_embed" not in hyperparams("DMC-walker-walk")


def test_from_zoo_applies_overrides(zoo):
    model = VMBRL3.from_zoo("MW-drawer-open", env=DotEnv(), size="tiny", pretrained="none", buffer_size=2000)
    assert model.size == "tiny" and model.pretrained is None and not model.policy.world_model.concat_embed


def test_shipped_registry_entries_are_complete():
    for name, entry in registry().items():
        for key in ("file", "sha256", "size", "encoder", "description", "data", "held_out_tasks", "commands"):
            assert key in entry, (name, key)


def test_the_shipped_checkpoint_loads_by_name():
    from vmbrl3_sb3.common.checkpoint import load_pretrained

    path = resolve_pretrained("metaworld-small")
    entry = registry()["metaworld-small"]
    assert sha256_of(path) == entry["sha256"] and path.stat().st_size <= 25_000_000
    ckpt = load_pretrained(path)
    assert ckpt.config["size"] == "small" and ckpt.config["encoder"] == "conv_mae"
    assert set(entry["held_out_tasks"]) >= {"drawer-open", "lever-pull", "door-open", "button-press-topdown",
                                            "window-open", "hammer"}
    model = VMBRL3(DotEnv(), pretrained="metaworld-small", buffer_size=1000)
    assert model.frozen and model.pretrained == "metaworld-small"
    for key, value in ckpt.task_agnostic.items():
        assert (model.policy.world_model.task_agnostic.state_dict()[key] == value).all(), key


@pytest.mark.parametrize("name", ["metaworld-small-mae", "metaworld-small-cnn", "dmc-small", "metaworld-varied-small"])
def test_the_other_small_checkpoints_load_by_name(name):
    """The ablation's mae / cnn checkpoints, dmc-small and metaworld-varied-small: their sha256 and size, and an
    agent with their encoder takes their weights (another encoder is refused)."""
    from vmbrl3_sb3.common.checkpoint import load_pretrained

    entry = registry()[name]
    path = resolve_pretrained(name)
    assert sha256_of(path) == entry["sha256"] and path.stat().st_size == entry["bytes"] <= 25_000_000
    ckpt = load_pretrained(path)
    assert ckpt.config["size"] == entry["size"] == "small" and ckpt.config["encoder"] == entry["encoder"]
    model = VMBRL3(DotEnv(), size="small", encoder=entry["encoder"], pretrained=name, buffer_size=1000)
    assert model.policy.encoder.kind == entry["encoder"]
    for key, value in ckpt.task_agnostic.items():
        assert (model.policy.world_model.task_agnostic.state_dict()[key] == value).all(), key
    other = "mae" if entry["encoder"] == "conv_mae" else "conv_mae"
    with pytest.raises(ValueError, match="encoder"):
        VMBRL3(DotEnv(), size="small", encoder=other, pretrained=name, buffer_size=1000)


@pytest.mark.parametrize("name, targets", [
    ("dmc-small", ["cheetah-run"]),
    ("metaworld-varied-small", ["drawer-open", "lever-pull", "door-open", "button-press-topdown", "window-open",
                                "hammer"]),
])
def test_the_varied_checkpoints_saw_no_target(name, targets):
    """dmc-small and metaworld-varied-small are pre-trained on videos in which their domain's targets (cheetah-run;
    the six Meta-world evaluation tasks) do not appear, and have the architecture of metaworld-small."""
    from vmbrl3_sb3.common.checkpoint import load_pretrained, read_pretrained_config

    entry = registry()[name]
    path = resolve_pretrained(name)
    seen = load_pretrained(path).info["data"]["tasks"]  # what the last stage's data folder held
    for target in targets:
        assert target in entry["held_out_tasks"] and target not in entry["data"]["tasks"] and target not in seen
    assert read_pretrained_config(path) == read_pretrained_config(resolve_pretrained("metaworld-small"))


def test_an_id_takes_the_zoos_checkpoint_and_hyperparameters():
    """``VMBRL3(env_id)``, the line users copy, is the zoo's pre-trained VMBRL3; explicit arguments win."""
    model = VMBRL3("MW-drawer-open", buffer_size=1000)
    assert model.pretrained == "metaworld-varied-small" and model.variant == "vmbrl3" and model.frozen
    assert not model.policy.world_model.concat_embed and model.learning_starts == 1000  # the zoo's MW settings
    shipped = load_pretrained(resolve_pretrained("metaworld-varied-small"))
    for key, value in shipped.task_agnostic.items():
        assert (model.policy.world_model.task_agnostic.state_dict()[key] == value).all(), key
    model = VMBRL3("MW-drawer-open", concat_embed=True, learning_starts=7, buffer_size=1000)
    assert model.policy.world_model.concat_embed and model.learning_starts == 7  # explicit arguments win


def test_explicit_none_and_envs_without_an_id_train_from_scratch_and_say_so():
    with pytest.warns(UserWarning, match="recorded as variant 'scratch'"):
        model = VMBRL3("MW-drawer-open", pretrained=None, buffer_size=1000)
    assert model.pretrained is None and model.variant == "scratch" and not model.frozen
    with pytest.warns(UserWarning, match="no pre-trained checkpoint for this DotEnv"):
        model = VMBRL3(DotEnv(), size="tiny", buffer_size=1000)
    assert model.pretrained is None and model.variant == "scratch"
    model = VMBRL3("MW-drawer-open", variant="scratch", buffer_size=1000)  # scratch drops the zoo's checkpoint
    assert model.pretrained is None and model.variant == "scratch"


def test_the_zoo_picks_the_checkpoint_of_the_size_preset():
    assert zoo_arguments("DMC-cheetah-run", {}, VMBRL3.defaults())["pretrained"] == "dmc-small"
    assert zoo_arguments("MW-drawer-open", {}, VMBRL3.defaults())["pretrained"] == "metaworld-varied-small"
    assert zoo_arguments("DMC-cheetah-run", {"size": "tiny"}, VMBRL3.defaults())["pretrained"] == "metaworld-tiny"
    with pytest.warns(UserWarning, match="size 'paper'"):
        paper = zoo_arguments("DMC-cheetah-run", {"size": "paper"}, VMBRL3.defaults())
    assert paper["pretrained"] is None and paper["variant"] == "scratch"
    given = zoo_arguments("DMC-cheetah-run", {"pretrained": "x.safetensors"}, VMBRL3.defaults())
    assert given["pretrained"] == "x.safetensors"


def test_the_tiny_checkpoint_is_shipped_and_is_the_tiny_default():
    """The quick check's checkpoint: shipped, verified, and what ``VMBRL3(id, size="tiny")`` loads."""
    entry = registry()["metaworld-tiny"]
    path = resolve_pretrained("metaworld-tiny")
    assert sha256_of(path) == entry["sha256"] and path.stat().st_size == entry["bytes"]
    model = VMBRL3("DMC-cheetah-run", size="tiny", buffer_size=1000)
    assert model.pretrained == "metaworld-tiny" and model.variant == "vmbrl3" and model.frozen
    for key, value in load_pretrained(path).task_agnostic.items():
        assert (model.policy.world_model.task_agnostic.state_dict()[key] == value).all(), key
