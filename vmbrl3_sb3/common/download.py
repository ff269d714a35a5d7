"""Verified downloads: a URL into a file, atomically, checked against a sha256 (and size) before it is kept.

The bytes stream into a temp file beside the target while their sha256 is computed; only a complete download
with the expected hash is renamed into place, so the target is either absent or verified. Network failures,
HTTP errors, truncated bodies and wrong hashes raise :class:`DownloadError`, one line naming the URL and the fix.
"""

from __future__ import annotations

import hashlib
import http.client
import sys
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path
from typing import BinaryIO

from vmbrl3_sb3.common.io import atomic_write

__all__ = ["PROGRESS_MIN_BYTES", "SCHEMES", "DownloadError", "download"]

SCHEMES = ("http", "https", "file")
PROGRESS_MIN_BYTES = 8 << 20
"""Downloads at least this large show a progress bar (on a terminal)."""
CHUNK = 1 << 20


class DownloadError(ValueError):
    """A download that failed or did not verify; nothing was written to the target."""


def _reason(err: BaseException) -> str:
    if isinstance(err, urllib.error.HTTPError):
        return f"HTTP {err.code} {err.reason}"
    if isinstance(err, urllib.error.URLError):
        err = err.reason if isinstance(err.reason, BaseException) else err
        if isinstance(err, str):
            return err
    if isinstance(err, OSError) and err.strerror:
        return err.strerror
    return str(err) or type(err).__name__


def _copy(response: BinaryIO, f: BinaryIO, url: str, expected_bytes: int | None, sha256: str,
          progress: bool | None) -> None:
    """Stream ``response`` into ``f``; raise DownloadError unless its length and sha256 are the expected ones."""
    from tqdm.auto import tqdm

    digest, received = hashlib.sha256(), 0
    large = expected_bytes is None or expected_bytes >= PROGRESS_MIN_BYTES
    disable = (None if large else True) if progress is None else not progress  # None: on a terminal only
    with tqdm(total=expected_bytes, unit="B", unit_scale=True, unit_divisor=1024, file=sys.stderr,
              desc=Path(urllib.parse.urlparse(url).path).name, disable=disable, leave=False) as bar:
        try:
            for chunk in iter(lambda: response.read(CHUNK), b""):
                digest.update(chunk)
                f.write(chunk)
                received += len(chunk)
                bar.update(len(chunk))
        except (http.client.IncompleteRead, ConnectionError, TimeoutError) as err:
            raise DownloadError(f"the download of {url} broke off after {received} bytes ({_reason(err)}); "
                                "run the command again to retry") from err
    if expected_bytes is not None and received != expected_bytes:
        raise DownloadError(f"the download of {url} is truncated: {received} of {expected_bytes} bytes arrived "
                            "(nothing was kept); run the command again to retry")
    actual = digest.hexdigest()
    if actual != sha256:
        raise DownloadError(f"{url} has sha256 {actual}, but {sha256} was expected: refusing it (nothing was kept); "
                            "the file at the URL is not the registered one: fix the url or the sha256")


def download(url: str, target: str | Path, sha256: str, size: int | None = None, timeout: float = 60.0,
             progress: bool | None = None) -> Path:
    """Download ``url`` to ``target`` atomically, keeping it only if its sha256 (and ``size`` in bytes) match.

    :param sha256: the expected hex digest (required: an unverified download is never kept).
    :param size: the expected size in bytes, if known (else the server's Content-Length is checked).
    :param progress: True / False forces the progress bar on / off; None shows it on a terminal for large files.
    :raises DownloadError: on a network or HTTP error, a truncated body or a wrong hash (``target`` is untouched).
    """
    target = Path(target)
    scheme = urllib.parse.urlparse(url).scheme
    if scheme not in SCHEMES:
        raise DownloadError(f"cannot download {url}: only {', '.join(s + '://' for s in SCHEMES)} URLs are "
                            "supported; fix the url")
    if not sha256:
        raise DownloadError(f"refusing to download {url} without a sha256 to check it against; add one")
    try:
        response = urllib.request.urlopen(url, timeout=timeout)  # noqa: S310 (the schemes are checked above)
    except urllib.error.HTTPError as err:
        hint = "the file is not there: fix the url" if err.code == 404 else "try again later, or fix the url"
        raise DownloadError(f"cannot download {url}: {_reason(err)}; {hint}") from err
    except (urllib.error.URLError, OSError) as err:
        raise DownloadError(f"cannot download {url}: {_reason(err)} (no network?); connect to the network and run "
                            f"again, or put the file (sha256 {sha256}) at {target} yourself") from err
    with response:
        length = response.headers.get("Content-Length") if scheme != "file" else None
        expected = size if size is not None else (int(length) if length and length.isdigit() else None)
        if size is not None and length and length.isdigit() and int(length) != size:
            raise DownloadError(f"{url} is {length} bytes, but {size} were expected: refusing it; fix the url "
                                "or the size")
        atomic_write(target, lambda f: _copy(response, f, url, expected, sha256, progress))
    return target
