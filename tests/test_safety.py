"""Loading files from strangers never runs their code; broken files give one clear error naming them.

The ``VMBRL3.load`` tests run once the agent's ``save``/``load`` use :mod:`vmbrl3_sb3.agent.safe_zip`
(skipped before that); the rest test :mod:`vmbrl3_sb3.agent.safe_zip` and the other loaders directly.
"""

from __future__ import annotations

import base64
import io
import json
import pickle
import resource
import struct
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch
from envs import DotEnv
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.vec_env import DummyVecEnv

from vmbrl3_sb3 import VMBRL3, safe_zip
from vmbrl3_sb3.agent.buffers import SequenceReplayBuffer
from vmbrl3_sb3.common.checkpoint import load_pretrained

FAST = dict(size="tiny", learning_starts=100, batch_size=4, batch_length=16, pretrain_gradient_steps=2,
            buffer_size=5_000, mae_batch_size=32, encoder_warmup_steps=0, encoder_lr_warmup=0)
WIRED = "load" in VMBRL3.__dict__ and "save" in VMBRL3.__dict__
needs_wiring = pytest.mark.skipif(not WIRED, reason="VMBRL3.save/load do not use vmbrl3_sb3.agent.safe_zip yet")


class Payload:
    """Pickles to a call of ``exec`` that writes a marker file: proof that code ran on load."""

    def __init__(self, marker: Path) -> None:
        self.code = f"open({str(marker)!r}, 'w').write('pwned')"

    def __reduce__(self):
        return (exec, (self.code,))


@pytest.fixture(scope="module")
def agent():
    model = VMBRL3(DotEnv(), seed=1, **FAST)
    model.learn(110)
    return model


def _sb3_zip(model) -> bytes:
    """The zip SB3's own ``save`` writes (no safe entry)."""
    buffer = io.BytesIO()
    BaseAlgorithm.save(model, buffer)
    return buffer.getvalue()


def _rewrite(raw: bytes, changes: dict[str, bytes]) -> bytes:
    """A copy of a zip with some entries replaced or added."""
    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(raw)) as src, zipfile.ZipFile(out, "w") as dst:
        for name in src.namelist():
            if name not in changes:
                dst.writestr(name, src.read(name))
        for name, value in changes.items():
            dst.writestr(name, value)
    return out.getvalue()


def _blob(marker: Path) -> dict[str, str]:
    return {":type:": "<class 'gymnasium.spaces.box.Box'>",
            ":serialized:": base64.b64encode(pickle.dumps(Payload(marker))).decode()}


def _poisoned(raw: bytes, marker: Path, key: str) -> bytes:
    """``raw`` with the ``data`` value of ``key`` replaced by (or added as) a code-running pickle."""
    with zipfile.ZipFile(io.BytesIO(raw)) as archive:
        data = json.loads(archive.read("data"))
    data[key] = _blob(marker)
    return _rewrite(raw, {"data": json.dumps(data).encode()})


def _safe_zip(model, tmp_path: Path, name: str = "agent.zip") -> Path:
    path = tmp_path / name
    safe_zip.write_safe_zip(path, _sb3_zip(model), model)
    return path


def _evil_pth(marker: Path) -> bytes:
    buffer = io.BytesIO()
    torch.save({"weight": torch.zeros(2), "hook": Payload(marker)}, buffer)
    return buffer.getvalue()


# -- the threat is real ------------------------------------------------------------------------------
def test_sb3_plain_load_runs_the_payload(agent, tmp_path):
    marker = tmp_path / "marker"
    path = tmp_path / "evil.zip"
    path.write_bytes(_poisoned(_sb3_zip(agent), marker, "observation_space"))
    load_from_zip_file(path)
    assert marker.read_text() == "pwned"


# -- safe_zip on its own ------------------------------------------------------------------------------
def test_every_pickled_value_of_a_trained_agent_has_a_rule(agent, recwarn):
    with zipfile.ZipFile(io.BytesIO(_sb3_zip(agent))) as archive:
        keys = safe_zip.serialized_keys(json.loads(archive.read("data")))
    assert {"observation_space", "action_space", "policy_class", "lr_schedule"} <= set(keys)
    extras = safe_zip.safe_save_extras(agent, keys)
    assert extras["unsupported"] == [] and set(extras["values"]) == set(keys)
    assert not [w for w in recwarn if issubclass(w.category, safe_zip.UnsafeSaveWarning)]
    json.dumps(extras, allow_nan=False)


def test_custom_objects_rebuild_every_pickled_value_without_unpickling(agent, tmp_path, monkeypatch):
    path = _safe_zip(agent, tmp_path)

    def refuse(*args, **kwargs):
        raise AssertionError("something was unpickled")

    monkeypatch.setattr("stable_baselines3.common.save_util.cloudpickle.loads", refuse)
    objects = safe_zip.custom_objects_for(path)
    assert objects["observation_space"] == agent.observation_space
    assert objects["action_space"] == agent.action_space
    assert objects["policy_class"] is agent.policy_class
    assert objects["lr_schedule"](0.3) == agent.lr_schedule(0.3)
    assert objects["train_freq"] == agent.train_freq
    assert list(objects["ep_info_buffer"]) == list(agent.ep_info_buffer)
    assert objects["_last_obs"] is None
    data, params, _ = load_from_zip_file(path, custom_objects=objects)
    assert data["observation_space"] == agent.observation_space and "policy" in params


def test_safe_load_data_ignores_a_poisoned_blob_and_never_runs_it(agent, tmp_path):
    marker = tmp_path / "marker"
    path = _safe_zip(agent, tmp_path)
    path.write_bytes(_poisoned(path.read_bytes(), marker, "observation_space"))
    data, params, variables = safe_zip.safe_load_data(path)
    assert data["observation_space"] == agent.observation_space
    assert set(params) == {name for name in agent._get_torch_save_params()[0]}
    assert variables == {}
    assert not marker.exists()


def test_unknown_pickled_value_is_refused_with_file_and_key(agent, tmp_path):
    marker = tmp_path / "marker"
    path = _safe_zip(agent, tmp_path)
    path.write_bytes(_poisoned(path.read_bytes(), marker, "sneaky"))
    with pytest.raises(ValueError, match=r"agent\.zip.*'sneaky'.*pickle"):
        safe_zip.prepare_load(path)
    assert not marker.exists()
    _, objects = safe_zip.prepare_load(path, custom_objects={"sneaky": 1})
    assert objects["sneaky"] == 1


def test_an_env_named_in_the_file_is_ignored(agent, tmp_path):
    path = _safe_zip(agent, tmp_path)
    with zipfile.ZipFile(path) as archive:
        data = json.loads(archive.read("data"))
    data["env"] = "DMC-cheetah-run"
    path.write_bytes(_rewrite(path.read_bytes(), {"data": json.dumps(data).encode()}))
    assert safe_zip.custom_objects_for(path)["env"] is None


def test_a_zip_of_another_algorithm_says_so(tmp_path):
    from stable_baselines3 import PPO

    PPO("MlpPolicy", "Pendulum-v1", n_steps=64, device="cpu").save(tmp_path / "ppo.zip")
    for load in (safe_zip.prepare_load, VMBRL3.load):
        with pytest.raises(ValueError, match=r"ppo\.zip is not a VMBRL3 agent: its policy is "
                                             r"stable_baselines3\.common\.policies\.ActorCriticPolicy .*PPO\.load"):
            load(tmp_path / "ppo.zip")


def test_zip_without_safe_entry_is_refused(agent, tmp_path):
    path = tmp_path / "plain.zip"
    path.write_bytes(_sb3_zip(agent))
    with pytest.raises(ValueError, match=r"plain\.zip.*stored only as a pickle"):
        safe_zip.custom_objects_for(path)


@pytest.mark.parametrize("spec", [
    {"shape": [3], "dtype": "object", "low": 0, "high": 1},
    {"shape": [1 << 32, 1 << 32], "dtype": "uint8", "low": 0, "high": 255},
    {"shape": [1 << 23], "dtype": "float64", "low": 0, "high": 1},  # 134 MB of bounds from a tiny JSON
    {"shape": [2], "dtype": "uint8", "low": 0, "high": 300},
    {"shape": [2], "dtype": "float32", "low": [0.0], "high": 1.0},
    "not an object",
])
def test_bad_safe_entry_is_refused(agent, tmp_path, spec):
    path = _safe_zip(agent, tmp_path)
    with zipfile.ZipFile(path) as archive:
        extras = json.loads(archive.read(safe_zip.SAFE_ENTRY))
    extras["values"]["observation_space"] = spec
    path.write_bytes(_rewrite(path.read_bytes(), {safe_zip.SAFE_ENTRY: json.dumps(extras).encode()}))
    with pytest.raises(ValueError, match=r"agent\.zip: cannot rebuild 'observation_space'"):
        safe_zip.prepare_load(path)


def test_box_round_trip():
    box = spaces.Box(low=np.array([-np.inf, 0.0]), high=np.array([np.inf, 2.5]), dtype=np.float64)
    spec = json.loads(json.dumps(safe_zip.space_to_json(box)))
    assert safe_zip.space_from_json(spec) == box
    with pytest.raises(safe_zip.Unsupported):
        safe_zip.space_to_json(spaces.Discrete(3))


def test_policy_pth_with_code_is_refused_naming_file_and_entry(agent, tmp_path):
    marker = tmp_path / "marker"
    path = _safe_zip(agent, tmp_path)
    path.write_bytes(_rewrite(path.read_bytes(), {"policy.pth": _evil_pth(marker)}))
    with pytest.raises(ValueError, match=r"agent\.zip: entry 'policy\.pth'.*Unsupported global: GLOBAL exec"):
        safe_zip.prepare_load(path)
    assert not marker.exists()


@pytest.mark.parametrize("damage", ["truncate", "flip", "text", "empty"])
def test_truncated_or_corrupted_zip_gives_one_clear_error(agent, tmp_path, damage):
    path = _safe_zip(agent, tmp_path)
    raw = bytearray(path.read_bytes())
    if damage == "truncate":
        raw = raw[: len(raw) // 2]
    elif damage == "flip":
        with zipfile.ZipFile(path) as archive:
            info = archive.getinfo("policy.pth")
        raw[info.header_offset + 200] ^= 0xFF
    elif damage == "text":
        raw = bytearray(b"definitely not a zip\n")
    else:
        raw = bytearray()
    path.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match=r"agent\.zip (is not a readable agent zip|is corrupted)"):
        safe_zip.check_readable_zip(path)
    with pytest.raises(ValueError, match=r"agent\.zip"):
        safe_zip.prepare_load(path)


def test_file_objects_and_suffix_rule(agent, tmp_path):
    buffer = io.BytesIO()
    assert safe_zip.write_safe_zip(buffer, _sb3_zip(agent), agent) is None
    stream = io.BytesIO(buffer.getvalue())
    stream.seek(0)
    assert "observation_space" in safe_zip.custom_objects_for(stream) and stream.tell() == 0
    written = safe_zip.write_safe_zip(tmp_path / "noext", buffer.getvalue(), agent)
    assert written == tmp_path / "noext.zip"
    assert zipfile.ZipFile(written).namelist().count(safe_zip.SAFE_ENTRY) == 1
    assert "policy_class" in safe_zip.custom_objects_for(tmp_path / "noext")


# -- size limits: zip bombs ---------------------------------------------------------------------------
def _deflated(prefix: bytes, zeros_mib: int) -> tuple[bytes, int, int]:
    """A raw deflate stream of ``prefix`` then ``zeros_mib`` MiB of zeros, built in O(1) time per MiB (each
    fully flushed MiB compresses to the same 1 kB), with its CRC and inflated size."""
    chunk = bytes(1 << 20)
    comp = zlib.compressobj(9, zlib.DEFLATED, -15)
    head = comp.compress(prefix) + comp.flush(zlib.Z_FULL_FLUSH)
    block = comp.compress(chunk) + comp.flush(zlib.Z_FULL_FLUSH)
    assert block == comp.compress(chunk) + comp.flush(zlib.Z_FULL_FLUSH)
    crc = zlib.crc32(prefix)
    for _ in range(zeros_mib):
        crc = zlib.crc32(chunk, crc)
    return head + block * zeros_mib + comp.flush(zlib.Z_FINISH), crc, len(prefix) + zeros_mib * chunk.__len__()


def _zip_with_bomb(raw: bytes, entry: str, prefix: bytes, zeros_mib: int) -> bytes:
    """A copy of the zip ``raw`` with ``entry`` replaced by a deflated member of ``prefix`` + ``zeros_mib`` MiB of
    zeros, written by hand (zipfile would take minutes to deflate it)."""
    with zipfile.ZipFile(io.BytesIO(raw)) as src:
        members = [(n, 0, src.read(n), zlib.crc32(src.read(n)), len(src.read(n))) for n in src.namelist() if n != entry]
    members.append((entry, 8, *_deflated(prefix, zeros_mib)))
    out, central = io.BytesIO(), io.BytesIO()
    for name, method, payload, crc, size in members:
        offset, encoded = out.tell(), name.encode()
        out.write(struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, method, 0, 0x21, crc, len(payload), size,
                              len(encoded), 0) + encoded + payload)
        central.write(struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, method, 0, 0x21, crc, len(payload),
                                  size, len(encoded), 0, 0, 0, 0, 0, offset) + encoded)
    start = out.tell()
    out.write(central.getvalue())
    out.write(struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, len(members), len(members), len(central.getvalue()), start, 0))
    return out.getvalue()


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


@pytest.mark.parametrize(("entry", "zeros_mib", "limit"), [("policy.pth", 1536, safe_zip.MAX_MEMBER_BYTES),
                                                           ("data", 64, safe_zip.MAX_TEXT_BYTES)])
def test_zip_bomb_is_refused_before_it_is_inflated(agent, tmp_path, entry, zeros_mib, limit):
    """A 1.5 GiB ``policy.pth`` of deflated zeros is a 1.6 MB file: refused from the zip's directory, unread."""
    path = tmp_path / "bomb.zip"
    path.write_bytes(_zip_with_bomb(_safe_zip(agent, tmp_path).read_bytes(), entry, b"", zeros_mib))
    with zipfile.ZipFile(path) as archive:
        assert archive.getinfo(entry).compress_size < 2 << 20
    before = _peak_rss_mib()
    for load in (safe_zip.prepare_load, VMBRL3.load):
        with pytest.raises(ValueError, match=rf"bomb\.zip: entry '{entry}' is {zeros_mib << 20} bytes, over the "
                                             rf"limit of {limit}; refusing to read it"):
            load(path)
    assert _peak_rss_mib() - before < 100


def test_limits_fit_a_paper_agent():
    """A ``paper`` agent's largest member (the world model's Adam state, 233 MB) and whole zip (435 MB) fit."""
    assert safe_zip.MAX_MEMBER_BYTES > 2 * 233_264_951 and safe_zip.MAX_TOTAL_BYTES > 2 * 434_751_101
    assert safe_zip.MAX_TEXT_BYTES > 100 * 78_103  # its data


def test_replay_buffer_bomb_is_refused_before_it_is_inflated(agent, tmp_path):
    """A replay buffer's ``meta`` member declaring 1.5 GiB (its .npy header says so too) is refused unread."""
    path = agent.replay_buffer.save(tmp_path / "replay.npz")
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "|u1", "fortran_order": False, "shape": (1536 << 20,)})
    path.write_bytes(_zip_with_bomb(path.read_bytes(), "meta.npy", header.getvalue(), 1536))
    before = _peak_rss_mib()
    with pytest.raises(ValueError, match=r"replay\.npz: .*'meta\.npy' is \d+ bytes, over the limit"):
        SequenceReplayBuffer.load(path)
    assert _peak_rss_mib() - before < 100


# -- other loaders ------------------------------------------------------------------------------------
def test_pretrained_checkpoint_that_is_a_pickle_is_refused(tmp_path):
    marker = tmp_path / "marker"
    path = tmp_path / "evil.safetensors"
    path.write_bytes(pickle.dumps({"encoder": Payload(marker)}))
    with pytest.raises(ValueError, match=r"evil\.safetensors is not a readable safetensors checkpoint"):
        load_pretrained(path)
    assert not marker.exists()


def test_truncated_pretrained_checkpoint_is_refused(tiny_checkpoint, tmp_path):
    raw = tiny_checkpoint.read_bytes()
    for cut in (4, 100, len(raw) - 10):
        path = tmp_path / f"cut{cut}.safetensors"
        path.write_bytes(raw[:cut])
        with pytest.raises(ValueError, match=rf"cut{cut}\.safetensors is not a readable safetensors"):
            load_pretrained(path)


def test_truncated_replay_buffer_is_refused(agent, tmp_path):
    path = agent.replay_buffer.save(tmp_path / "replay.npz")
    raw = path.read_bytes()
    for cut in (10, len(raw) // 2, len(raw) - 30):
        broken = tmp_path / f"replay{cut}.npz"
        broken.write_bytes(raw[:cut])
        with pytest.raises(ValueError, match=rf"replay{cut}\.npz: truncated, corrupt"):
            SequenceReplayBuffer.load(broken)


# -- VMBRL3.load (needs the wiring) -------------------------------------------------------------------
@needs_wiring
def test_vmbrl3_save_load_never_unpickles(agent, tmp_path, monkeypatch):
    agent.save(tmp_path / "agent")
    with zipfile.ZipFile(tmp_path / "agent.zip") as archive:
        assert safe_zip.SAFE_ENTRY in archive.namelist()

    def refuse(*args, **kwargs):
        raise AssertionError("something was unpickled")

    monkeypatch.setattr("stable_baselines3.common.save_util.cloudpickle.loads", refuse)
    loaded = VMBRL3.load(tmp_path / "agent", env=DummyVecEnv([DotEnv]))
    assert loaded.observation_space == agent.observation_space and loaded._n_updates == agent._n_updates
    obs = np.random.default_rng(0).integers(0, 255, (1, 3, 64, 64), dtype=np.uint8)
    torch.manual_seed(0)
    expected, _ = agent.predict(obs, deterministic=True)
    torch.manual_seed(0)
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], expected)
    loaded.learn(10, reset_num_timesteps=False)


@needs_wiring
def test_vmbrl3_save_to_an_open_file_is_loadable(agent, tmp_path):
    with open(tmp_path / "stream.zip", "wb") as f:
        agent.save(f)
    assert VMBRL3.load(tmp_path / "stream.zip").num_timesteps == agent.num_timesteps


@needs_wiring
def test_vmbrl3_load_ignores_a_poisoned_space(agent, tmp_path):
    marker = tmp_path / "marker"
    agent.save(tmp_path / "agent.zip")
    path = tmp_path / "agent.zip"
    path.write_bytes(_poisoned(path.read_bytes(), marker, "observation_space"))
    loaded = VMBRL3.load(path)
    assert loaded.observation_space == agent.observation_space
    assert not marker.exists()


@needs_wiring
def test_vmbrl3_load_refuses_unknown_pickles_and_code_in_pth(agent, tmp_path):
    marker = tmp_path / "marker"
    agent.save(tmp_path / "agent.zip")
    path = tmp_path / "agent.zip"
    good = path.read_bytes()
    path.write_bytes(_poisoned(good, marker, "sneaky"))
    with pytest.raises(ValueError, match=r"agent\.zip.*'sneaky'"):
        VMBRL3.load(path)
    path.write_bytes(_rewrite(good, {"policy.pth": _evil_pth(marker)}))
    with pytest.raises(ValueError, match=r"agent\.zip: entry 'policy\.pth'"):
        VMBRL3.load(path)
    path.write_bytes(good[: len(good) // 3])
    with pytest.raises(ValueError, match=r"agent\.zip is not a readable agent zip"):
        VMBRL3.load(path)
    assert not marker.exists()
