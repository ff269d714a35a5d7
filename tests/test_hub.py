"""``vmbrl3 zoo push`` / ``pull`` through huggingface_hub against a fake Hub on 127.0.0.1: agents and checkpoints
round-trip with their sha256, a tampered or missing file is refused, and a pushed checkpoint's registry entry
downloads through the zoo resolver."""

import shutil
import sys

import pytest
import yaml
from envs import DotEnv
from fake_hub import fake_hub
from loopback import refused_url

from vmbrl3_sb3.app.cli import main
from vmbrl3_sb3.app.hub import HubError, pull, push
from vmbrl3_sb3.common.zoo import resolve_pretrained, sha256_of

pytest.importorskip("huggingface_hub")
REPO = "someone/vmbrl3-tiny"


@pytest.fixture
def hub(tmp_path, monkeypatch):
    monkeypatch.setenv("VMBRL3_HOME", str(tmp_path / "home"))
    monkeypatch.setenv("HF_TOKEN", "hf_test_token")
    with fake_hub() as server:
        monkeypatch.setenv("HF_ENDPOINT", server.url)
        yield server


@pytest.fixture(scope="module")
def agent_zip(tmp_path_factory):
    from vmbrl3_sb3 import VMBRL3

    path = tmp_path_factory.mktemp("agent") / "agent.zip"
    VMBRL3(DotEnv(), size="tiny", buffer_size=1000, seed=0).save(path)
    return path


def test_a_checkpoint_round_trips_and_its_entry_resolves(hub, tiny_checkpoint, tmp_path, monkeypatch):
    pushed = push(tiny_checkpoint, REPO)
    sha = sha256_of(tiny_checkpoint)
    assert hub.files[(REPO, "tiny.safetensors")] == tiny_checkpoint.read_bytes()
    assert hub.files[(REPO, "tiny.safetensors.sha256")] == f"{sha}  tiny.safetensors\n".encode()
    assert pushed.entry == {"file": "tiny.safetensors", "sha256": sha, "bytes": tiny_checkpoint.stat().st_size,
                            "size": "tiny", "encoder": "conv_mae", "image_size": 64,
                            "url": f"{hub.url}/{REPO}/resolve/main/tiny.safetensors"}
    path = pull(REPO, "tiny.safetensors")
    assert path == tmp_path / "home" / "pretrained" / "tiny.safetensors" and sha256_of(path) == sha
    # the pushed entry in a registry: the resolver downloads it by name (its url branch), verified
    zoo = tmp_path / "zoo"
    zoo.mkdir()
    shutil.copy("zoo_configs/vmbrl3.yml", zoo / "vmbrl3.yml")
    (zoo / "pretrained.yml").write_text(yaml.safe_dump({"tiny-hub": {**pushed.entry, "file": "tiny-hub.safetensors"}}))
    monkeypatch.setenv("VMBRL3_ZOO", str(zoo))
    resolved = resolve_pretrained("tiny-hub")
    assert resolved == tmp_path / "home" / "pretrained" / "tiny-hub.safetensors" and sha256_of(resolved) == sha


def test_an_agent_round_trips_and_loads(hub, agent_zip, tmp_path):
    from vmbrl3_sb3 import VMBRL3

    pushed = push(agent_zip, REPO, path_in_repo="agents/dot.zip")
    assert pushed.entry == {} and pushed.path_in_repo == "agents/dot.zip"
    out = pull(REPO, "agents/dot.zip", out=tmp_path / "pulled.zip")
    assert sha256_of(out) == sha256_of(agent_zip)
    assert VMBRL3.load(out).size == "tiny"


def test_tampered_missing_and_foreign_files_are_refused(hub, tiny_checkpoint, tmp_path):
    push(tiny_checkpoint, REPO)
    hub.corrupt["tiny.safetensors"] = tiny_checkpoint.read_bytes()[:-1] + b"\0"
    with pytest.raises(HubError, match=r"tiny.safetensors from someone/vmbrl3-tiny has sha256 .* refusing it"):
        pull(REPO, "tiny.safetensors")
    assert not (tmp_path / "home" / "pretrained").exists()
    with pytest.raises(HubError, match="has no nothing.safetensors.sha256 to check"):
        pull(REPO, "nothing.safetensors")
    with pytest.raises(HubError, match="cannot pull nothing.safetensors .*: the repository has no such file"):
        pull(REPO, "nothing.safetensors", sha256="0" * 64)
    with pytest.raises(HubError, match="the repository does not exist or is private"):
        pull("someone/other", "tiny.safetensors", sha256="0" * 64)
    foreign = tmp_path / "notes.zip"
    foreign.write_bytes(b"PK not really")
    with pytest.raises(ValueError, match="not a readable agent zip"):
        push(foreign, REPO)
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(HubError, match=r"push takes an agent .zip .* or a pre-trained .safetensors"):
        push(tmp_path / "notes.txt", REPO)


def test_cli_push_and_pull(hub, tiny_checkpoint, tmp_path, capsys):
    assert main(["zoo", "push", str(tiny_checkpoint), "--repo-id", REPO]) == 0
    out = capsys.readouterr().out
    entry = yaml.safe_load(out.split("to use it by name:\n", 1)[1])
    assert entry["tiny"]["sha256"] == sha256_of(tiny_checkpoint) and entry["tiny"]["url"].startswith(hub.url)
    assert main(["zoo", "pull", REPO, "tiny.safetensors", "--out", str(tmp_path / "got.safetensors")]) == 0
    assert "sha256 verified" in capsys.readouterr().out and (tmp_path / "got.safetensors").is_file()
    assert main(["zoo", "pull", REPO, "missing.safetensors", "--sha256", "0" * 64]) == 2
    err = capsys.readouterr().err
    assert err.startswith("vmbrl3: error: cannot pull missing.safetensors") and len(err.strip().splitlines()) == 1


def test_no_network_is_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("VMBRL3_HOME", str(tmp_path / "home"))
    monkeypatch.setenv("HF_ENDPOINT", refused_url("").rstrip("/"))
    assert main(["zoo", "pull", REPO, "tiny.safetensors", "--sha256", "0" * 64]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"vmbrl3: error: cannot pull tiny.safetensors from {REPO}: ") and "network" in err
    assert len(err.strip().splitlines()) == 1, err


def test_push_without_network_is_one_line(tiny_checkpoint, monkeypatch, capsys):
    monkeypatch.setenv("HF_ENDPOINT", refused_url("").rstrip("/"))
    monkeypatch.setenv("HF_TOKEN", "hf_test_token")
    assert main(["zoo", "push", str(tiny_checkpoint), "--repo-id", REPO]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"vmbrl3: error: cannot push {tiny_checkpoint} to {REPO}: ") and "network" in err
    assert len(err.strip().splitlines()) == 1, err


def test_without_huggingface_hub_the_error_names_the_extra(tiny_checkpoint, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "huggingface_hub", None)  # as if not installed
    assert main(["zoo", "pull", REPO, "tiny.safetensors"]) == 2
    assert 'need huggingface_hub; install it with: pip install "vmbrl3-sb3[hub]"' in capsys.readouterr().err
