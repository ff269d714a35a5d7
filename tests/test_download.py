"""The zoo resolver's URL branch against an HTTP server on 127.0.0.1: good, wrong hash, truncated, 404, refused;
and registry ``file:`` names that would reach outside the cache."""

import hashlib
import re
import shutil

import pytest
import yaml
from loopback import refused_url, send, serve

from vmbrl3_sb3.app.cli import main
from vmbrl3_sb3.common.download import DownloadError, download
from vmbrl3_sb3.common.zoo import resolve_pretrained, sha256_of

PAYLOAD = bytes(range(256)) * 4096  # 1 MiB
SHA = hashlib.sha256(PAYLOAD).hexdigest()


def _handler(request):
    body = PAYLOAD
    if request.path == "/good.bin":
        send(request, body)
    elif request.path == "/truncated.bin":
        send(request, body[: len(body) // 3], length=len(body))  # declares all, sends a third, closes
    elif request.path == "/other.bin":
        send(request, body[::-1])
    else:
        send(request, b"not found", status=404)


@pytest.fixture
def server():
    with serve(_handler) as url:
        yield url



def _leftovers(folder):
    return sorted(p.name for p in folder.iterdir()) if folder.exists() else []


def test_a_good_download_is_verified_and_kept(server, tmp_path, capsys):
    target = tmp_path / "cache" / "good.bin"
    assert download(f"{server}/good.bin", target, sha256=SHA, size=len(PAYLOAD), progress=False) == target
    assert target.read_bytes() == PAYLOAD and _leftovers(target.parent) == ["good.bin"]
    assert capsys.readouterr().err == ""
    download(f"{server}/good.bin", tmp_path / "again.bin", sha256=SHA, progress=True)  # a large file's bar
    bar = capsys.readouterr().err
    assert "good.bin:" in bar and "1.00M" in bar


@pytest.mark.parametrize("path,size,match", [
    ("/other.bin", None, r"has sha256 [0-9a-f]{64}, but [0-9a-f]{64} was expected: refusing it \(nothing was kept\)"),
    ("/truncated.bin", None, r"broke off after \d+ bytes|is truncated: \d+ of 1048576 bytes arrived"),
    ("/good.bin", 1000, r"is 1048576 bytes, but 1000 were expected"),
    ("/missing.bin", None, r"HTTP 404 Not Found; the file is not there: fix the url"),
])
def test_a_bad_download_leaves_nothing(server, tmp_path, path, size, match):
    target = tmp_path / "cache" / "file.bin"
    target.parent.mkdir()
    with pytest.raises(DownloadError, match=match) as err:
        download(f"{server}{path}", target, sha256=SHA, size=size, progress=False)
    assert server + path in str(err.value)
    assert _leftovers(target.parent) == []  # no target, no temp file


def test_no_network_and_bad_urls_are_clear(tmp_path):
    url = refused_url()
    with pytest.raises(DownloadError, match=rf"cannot download {url}: .*(refused|Errno).*\(no network\?\); "
                                            "connect to the network and run again, or put the file"):
        download(url, tmp_path / "x.bin", sha256=SHA)
    with pytest.raises(DownloadError, match="only http://, https://, file:// URLs"):
        download("ftp://127.0.0.1/x", tmp_path / "x.bin", sha256=SHA)
    with pytest.raises(DownloadError, match="without a sha256"):
        download("http://127.0.0.1/x", tmp_path / "x.bin", sha256="")
    assert _leftovers(tmp_path) == []


@pytest.fixture
def url_zoo(tmp_path, monkeypatch, tiny_checkpoint, server):
    """A zoo whose entries download from the loopback server: good, wrong hash, truncated, missing, refused."""
    data = tiny_checkpoint.read_bytes()
    sha = sha256_of(tiny_checkpoint)

    def handler(request):
        if request.path == "/tiny.safetensors":
            send(request, data)
        elif request.path == "/truncated.safetensors":
            send(request, data[:1000], length=len(data))
        else:
            send(request, b"", status=404)

    folder = tmp_path / "zoo"
    folder.mkdir()
    monkeypatch.setenv("VMBRL3_ZOO", str(folder))
    monkeypatch.setenv("VMBRL3_HOME", str(tmp_path / "cache"))
    shutil.copy("zoo_configs/vmbrl3.yml", folder / "vmbrl3.yml")
    with serve(handler) as url:
        entries = {
            "good": {"file": "good.safetensors", "sha256": sha, "bytes": len(data), "url": f"{url}/tiny.safetensors"},
            "wrong-hash": {"file": "wrong.safetensors", "sha256": "0" * 64, "url": f"{url}/tiny.safetensors"},
            "truncated": {"file": "trunc.safetensors", "sha256": sha, "url": f"{url}/truncated.safetensors"},
            "missing": {"file": "missing.safetensors", "sha256": sha, "url": f"{url}/gone.safetensors"},
            "offline": {"file": "offline.safetensors", "sha256": sha, "url": refused_url("/tiny.safetensors")},
            "dotdot": {"file": "../../escaped.safetensors", "sha256": sha, "url": f"{url}/tiny.safetensors"},
            "absolute": {"file": str(tmp_path / "abs.safetensors"), "sha256": sha, "url": f"{url}/tiny.safetensors"},
            "nested": {"file": "sub/dir.safetensors", "sha256": sha, "url": f"{url}/tiny.safetensors"},
        }
        (folder / "pretrained.yml").write_text(yaml.safe_dump(entries))
        yield tmp_path / "cache" / "pretrained"


def test_the_resolver_downloads_once_and_verifies(url_zoo, tiny_checkpoint):
    path = resolve_pretrained("good")
    assert path == url_zoo / "good.safetensors" and sha256_of(path) == sha256_of(tiny_checkpoint)
    assert resolve_pretrained("good") == path  # from the cache now
    assert _leftovers(url_zoo) == ["good.safetensors"]


@pytest.mark.parametrize("name,match", [
    ("wrong-hash", "pre-trained checkpoint 'wrong-hash': http://127.0.0.1:.* has sha256 .* refusing it"),
    ("truncated", "pre-trained checkpoint 'truncated': the download of .* (broke off|is truncated)"),
    ("missing", "pre-trained checkpoint 'missing': cannot download .*/gone.safetensors: HTTP 404"),
    ("offline", r"cannot download http://127.0.0.1:\d+/tiny.safetensors: .*\(no network\?\); connect"),
    ("dotdot", r"zoo entry 'dotdot' has file '../../escaped.safetensors': it must be a plain file name"),
    ("absolute", r"zoo entry 'absolute' has file '.*abs.safetensors': it must be a plain file name"),
    ("nested", r"zoo entry 'nested' has file 'sub/dir.safetensors': it must be a plain file name"),
])
def test_cli_download_errors_are_one_line(url_zoo, tmp_path, capsys, name, match):
    """`vmbrl3 train --pretrained NAME` ends with one line `vmbrl3: error: ...` (exit 2), nothing written."""
    argv = ["train", "--env", "tests.envs:DotEnv", "--pretrained", name, "--size", "tiny", "--log-dir",
            str(tmp_path / "runs"), "--steps", "10", "--no-progress"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("vmbrl3: error: ") and len(err.strip().splitlines()) == 1, err
    assert re.search(match, err), err
    assert _leftovers(url_zoo) == [] and not (tmp_path / "escaped.safetensors").exists()
    assert not (tmp_path / "abs.safetensors").exists()


def test_zoo_pull_by_name_downloads_ahead_of_time(url_zoo, capsys):
    assert main(["zoo", "pull", "good"]) == 0
    assert f"good: {url_zoo / 'good.safetensors'} (sha256 verified)" in capsys.readouterr().out
    assert main(["zoo", "pull", "offline"]) == 2
    err = capsys.readouterr().err
    assert "cannot download" in err and "no network?" in err and len(err.strip().splitlines()) == 1
