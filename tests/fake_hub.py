"""A minimal Hugging Face Hub on 127.0.0.1 for push/pull tests: the routes huggingface_hub's ``create_repo``,
``create_commit`` (regular, base64 uploads) and ``hf_hub_download`` use, with files kept in memory."""

from __future__ import annotations

import base64
import contextlib
import hashlib
import json
import re
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler

from loopback import send, serve

COMMIT = "0123456789abcdef0123456789abcdef01234567"


class FakeHub:
    """``files[(repo_id, path)] = bytes``; ``corrupt`` maps a path to the bytes served instead (a tampered file)."""

    def __init__(self) -> None:
        self.files: dict[tuple[str, str], bytes] = {}
        self.corrupt: dict[str, bytes] = {}
        self.repos: set[str] = set()
        self.url = ""

    def _json(self, request: BaseHTTPRequestHandler, value: object, status: int = 200) -> None:
        send(request, json.dumps(value).encode(), status, headers={"Content-Type": "application/json"})

    def handle(self, request: BaseHTTPRequestHandler) -> None:
        path = request.path.split("?")[0]
        body = request.rfile.read(int(request.headers.get("Content-Length") or 0)) if request.command == "POST" else b""
        if path == "/api/repos/create":
            payload = json.loads(body)
            repo = f"{payload['organization']}/{payload['name']}" if payload.get("organization") else payload["name"]
            self.repos.add(repo)
            return self._json(request, {"url": f"{self.url}/{repo}", "name": repo})
        if match := re.fullmatch(r"/api/models/(.+)/preupload/([^/]+)", path):
            files = json.loads(body)["files"]
            return self._json(request, {"files": [{"path": f["path"], "uploadMode": "regular", "shouldIgnore": False}
                                                  for f in files]})
        if match := re.fullmatch(r"/api/models/(.+)/commit/([^/]+)", path):
            repo = match.group(1)
            for line in body.splitlines():
                item = json.loads(line)
                if item["key"] == "file":
                    self.files[(repo, item["value"]["path"])] = base64.b64decode(item["value"]["content"])
            return self._json(request, {"commitUrl": f"{self.url}/{repo}/commit/{COMMIT}", "commitOid": COMMIT,
                                        "pullRequestUrl": None})
        if match := re.fullmatch(r"/(.+)/resolve/([^/]+)/(.+)", path):
            repo, _, name = match.groups()
            if repo not in self.repos:
                return send(request, b"", 404, headers={"X-Error-Code": "RepoNotFound"})
            if (repo, name) not in self.files:
                return send(request, b"", 404, headers={"X-Error-Code": "EntryNotFound"})
            data = self.corrupt.get(name, self.files[(repo, name)])
            etag = hashlib.sha256(data).hexdigest()
            return send(request, data, headers={"ETag": f'"{etag}"', "X-Repo-Commit": COMMIT})
        return send(request, b"", 404)


@contextlib.contextmanager
def fake_hub() -> Iterator[FakeHub]:
    """A :class:`FakeHub` served on a loopback port for the block (``hub.url`` is its endpoint)."""
    hub = FakeHub()
    with serve(hub.handle) as url:
        hub.url = url
        yield hub
