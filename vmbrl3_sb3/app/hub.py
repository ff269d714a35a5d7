"""Share trained agents (``.zip``) and pre-trained stage-1+2 checkpoints (``.safetensors``) on the Hugging Face Hub.

:func:`push` uploads a file with a ``<file>.sha256`` beside it (``sha256sum`` format) in one commit, and for a
checkpoint returns the ``pretrained.yml`` entry (file, sha256, bytes, size, encoder, url) that lets
``VMBRL3(..., pretrained=NAME)`` download it. :func:`pull` downloads a file and checks it against that
``.sha256`` (or a digest you give) before it is used: a checkpoint lands in the zoo cache
(``$VMBRL3_HOME/pretrained/``), an agent where you ask. The client is ``huggingface_hub`` (the ``hub`` extra);
``HF_ENDPOINT`` points it at another hub, ``HF_TOKEN`` (or ``hf auth login``) authenticates uploads.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vmbrl3_sb3.common.io import atomic_write
from vmbrl3_sb3.common.zoo import cache_dir, sha256_of

__all__ = ["HubError", "Pushed", "pull", "push"]

KINDS = {".zip": "agent", ".safetensors": "checkpoint"}
INSTALL = 'pip install "vmbrl3-sb3[hub]"'


class HubError(ValueError):
    """A hub operation that failed or did not verify (one line naming the problem and the fix)."""


@dataclass
class Pushed:
    """What :func:`push` uploaded: the file's URL, sha256, size, and (checkpoints) its ``pretrained.yml`` entry."""

    repo_id: str
    path_in_repo: str
    url: str
    sha256: str
    bytes: int
    commit_url: str
    entry: dict[str, Any] = field(default_factory=dict)


def _hub() -> Any:
    try:
        import huggingface_hub
    except ImportError as err:
        raise HubError(f"vmbrl3 zoo push/pull need huggingface_hub; install it with: {INSTALL}") from err
    return huggingface_hub


def _endpoint(endpoint: str | None) -> str | None:
    """The given endpoint, else ``$HF_ENDPOINT`` read now (the library reads it once, at import)."""
    return endpoint or os.environ.get("HF_ENDPOINT") or None


def _kind(path: Path) -> str:
    kind = KINDS.get(path.suffix)
    if kind is None:
        raise HubError(f"{path}: push takes an agent .zip (model.save) or a pre-trained .safetensors "
                       f"(vmbrl3 pretrain), not a {path.suffix or 'suffix-less'} file")
    return kind


def _check(path: Path, kind: str) -> dict[str, Any]:
    """Refuse a file that is not what its suffix says; a checkpoint's config (size, encoder, ...)."""
    if kind == "agent":
        from vmbrl3_sb3.agent.safe_zip import check_readable_zip

        check_readable_zip(path)
        return {}
    from vmbrl3_sb3.common.checkpoint import load_pretrained

    return load_pretrained(path).config


def _hub_error(err: Exception, what: str, fix: str) -> HubError:
    hub = _hub()
    errors = hub.errors
    if isinstance(err, errors.RepositoryNotFoundError):
        why = "the repository does not exist or is private (log in with `hf auth login` or set HF_TOKEN)"
    elif isinstance(err, errors.RevisionNotFoundError):
        why = "that revision does not exist"
    elif isinstance(err, errors.EntryNotFoundError):
        why = "the repository has no such file"
    elif isinstance(err, errors.HfHubHTTPError):
        status = getattr(getattr(err, "response", None), "status_code", None)
        why = f"HTTP {status}" if status else str(err).splitlines()[0]
    else:
        why = (str(err).splitlines() or [type(err).__name__])[0]
    return HubError(f"{what}: {why}; {fix}")


def push(path: str | Path, repo_id: str, path_in_repo: str | None = None, revision: str | None = None,
         private: bool = False, commit_message: str | None = None, token: str | None = None,
         endpoint: str | None = None) -> Pushed:
    """Upload an agent zip or a pre-trained checkpoint, with its ``.sha256``, to ``repo_id`` (created if needed).

    :param path_in_repo: the file's name in the repository (default: its own name).
    :param token: a write token (default: ``HF_TOKEN`` or the one ``hf auth login`` stored).
    """
    hub = _hub()
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"nothing to push at {path}: give an agent .zip or a .safetensors checkpoint")
    kind = _kind(path)
    config = _check(path, kind)
    name = path_in_repo or path.name
    digest, size = sha256_of(path), path.stat().st_size
    endpoint = _endpoint(endpoint)
    api = hub.HfApi(endpoint=endpoint, token=token)
    operations = [hub.CommitOperationAdd(path_in_repo=name, path_or_fileobj=str(path)),
                  hub.CommitOperationAdd(path_in_repo=f"{name}.sha256",
                                         path_or_fileobj=f"{digest}  {Path(name).name}\n".encode())]
    what = f"cannot push {path} to {repo_id}"
    try:
        api.create_repo(repo_id, private=private, exist_ok=True)
        commit = api.create_commit(repo_id, operations, commit_message=commit_message or f"Upload {name} ({kind})",
                                   revision=revision)
    except (hub.errors.HfHubHTTPError, OSError, ValueError, *_network_errors()) as err:
        raise _hub_error(err, what, "check the repo id, your write token (HF_TOKEN) and the network") from err
    url = hub.hf_hub_url(repo_id, name, revision=revision or "main", endpoint=endpoint)
    entry: dict[str, Any] = {}
    if kind == "checkpoint":
        entry = {"file": Path(name).name, "sha256": digest, "bytes": size, "size": config.get("size"),
                 "encoder": config.get("encoder"), "image_size": config.get("image_size"), "url": url}
    return Pushed(repo_id, name, url, digest, size, str(commit.commit_url), entry)


def _expected_sha256(hub: Any, repo_id: str, filename: str, revision: str | None, endpoint: str | None,
                     token: str | None, folder: Path) -> str:
    """The digest in the repository's ``<filename>.sha256`` (as :func:`push` writes it)."""
    try:
        sidecar = hub.hf_hub_download(repo_id, f"{filename}.sha256", revision=revision, endpoint=endpoint,
                                      token=token, cache_dir=folder)
    except hub.errors.EntryNotFoundError as err:
        raise HubError(f"{repo_id} has no {filename}.sha256 to check {filename} against; pass the digest with "
                       "--sha256 HEX (sha256=...)") from err
    words = Path(sidecar).read_text().split()
    digest = words[0].lower() if words else ""
    if len(digest) != 64 or any(c not in "0123456789abcdef" for c in digest):
        raise HubError(f"{repo_id}'s {filename}.sha256 holds no sha256 digest; pass one with --sha256 HEX")
    return digest


def _network_errors() -> tuple[type[BaseException], ...]:
    """Connection failures of the HTTP client huggingface_hub uses (httpx2, httpx, or requests: by version)."""
    errors: list[type[BaseException]] = [ConnectionError, TimeoutError]
    for module, name in (("httpx2", "TransportError"), ("httpx", "TransportError"), ("requests", "ConnectionError"),
                         ("requests", "Timeout")):
        try:
            errors.append(getattr(__import__(module), name))
        except (ImportError, AttributeError):
            continue
    return tuple(errors)


def _reachable(hub: Any, repo_id: str, filename: str, revision: str | None, endpoint: str | None,
               token: str | None, what: str) -> None:
    """One HEAD request without retries: no network fails now with one clear line, not after minutes of backoff."""
    url = hub.hf_hub_url(repo_id, filename, revision=revision, endpoint=endpoint)
    try:
        hub.get_hf_file_metadata(url, token=token, timeout=30)
    except hub.errors.HfHubHTTPError:
        return  # the server answered: hf_hub_download reports what (no repo, no file) the usual way
    except _network_errors() as err:
        where = endpoint or hub.constants.ENDPOINT
        raise HubError(f"{what}: cannot reach {where} ({type(err).__name__}: {err}; no network?); connect to the "
                       "network and run again, or set HF_ENDPOINT to a hub you can reach") from err


def pull(repo_id: str, filename: str, out: str | Path | None = None, revision: str | None = None,
         sha256: str | None = None, token: str | None = None, endpoint: str | None = None) -> Path:
    """Download ``filename`` of ``repo_id``, verify its sha256, and place it; returns where it is.

    A ``.safetensors`` checkpoint goes to ``out`` or ``$VMBRL3_HOME/pretrained/<name>`` (then
    ``pretrained=PATH`` or a registry entry of that ``file`` finds it); an agent zip to ``out`` or ``./<name>``.

    :param sha256: the expected digest (default: the repository's ``<filename>.sha256``).
    """
    hub = _hub()
    kind = _kind(Path(filename))
    endpoint = _endpoint(endpoint)
    folder = cache_dir() / "hub"
    what = f"cannot pull {filename} from {repo_id}"
    fix = "check the repo id, the file name and the network"
    try:
        _reachable(hub, repo_id, filename, revision, endpoint, token, what)
        expected = (sha256 or "").lower() or _expected_sha256(hub, repo_id, filename, revision, endpoint, token, folder)
        downloaded = Path(hub.hf_hub_download(repo_id, filename, revision=revision, endpoint=endpoint, token=token,
                                              cache_dir=folder))
    except HubError:
        raise
    except (hub.errors.HfHubHTTPError, hub.errors.EntryNotFoundError, OSError, ValueError) as err:
        raise _hub_error(err, what, fix) from err
    actual = sha256_of(downloaded)
    if actual != expected:
        downloaded.resolve().unlink(missing_ok=True)  # the blob in the cache, then its link
        downloaded.unlink(missing_ok=True)
        raise HubError(f"{filename} from {repo_id} has sha256 {actual}, but {expected} was expected: refusing it "
                       "(removed); the file in the repository is not the one its digest names")
    name = Path(filename).name
    default = cache_dir() / "pretrained" / name if kind == "checkpoint" else Path.cwd() / name
    target = Path(out) if out is not None else default
    with open(downloaded, "rb") as source:
        atomic_write(target, lambda f: shutil.copyfileobj(source, f))
    return target
