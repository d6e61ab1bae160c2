"""Shards from anywhere: `data.root` and every `data.sources[*].path` may be a local directory or a URL.

    /data/mt10, data/mt10        local files
    http://host/mt10, https://   HTTP(S), read with Range requests: a dropped connection (an error, or the body
                                 ending before its Content-Length) is reopened at the byte it stopped at, with
                                 exponential backoff, `RETRIES` times; then ShardReadError names the shard and
                                 the byte. A resumed read continues the same byte stream, so no sample is lost
                                 or read twice.
    s3://bucket/mt10, gs://...   through fsspec (`pip install fsspec s3fs` / `gcsfs`; a missing one is named)
    pipe:CMD                     a command whose stdout is the shard (webdataset's convention), e.g.
                                 `pipe:curl -s http://host/mt10/` as the root; the shard name is appended to the
                                 command. A command that exits non-zero is a ShardReadError naming it.

A URL root holds the same files as a local one: manifest.json (with the normalisation statistics) and the
shards it lists, joined to the root with "/". `data.cache_dir` keeps a local copy of every shard read (written
to a temporary name, then renamed, so a torn download is never used); later reads are local.
"""

from __future__ import annotations

import hashlib
import http.client
import io
import os
import shlex
import subprocess
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import BinaryIO

__all__ = ["ShardReadError", "is_remote", "join", "local_copy", "open_shard", "read_bytes"]

SCHEMES = ("http://", "https://", "s3://", "gs://", "pipe:")
RETRIES = 5
BACKOFF_S = 0.5  # first retry's wait; doubled each time
TIMEOUT_S = 60.0


class ShardReadError(OSError):
    """A shard (or manifest) that could not be read after retries; the message names it. Its text stays the
    first argument even after webdataset appends the stream and URL to `args`."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


def is_remote(url: str | os.PathLike) -> bool:
    return isinstance(url, str) and url.startswith(SCHEMES)


def join(root: str | os.PathLike, name: str) -> str:
    """`name` inside dataset root `root` (a URL's "/" join, or a local path)."""
    if is_remote(root):
        return root + name if root.startswith("pipe:") else root.rstrip("/") + "/" + name
    return str(Path(root) / name)


class _HTTPReader(io.RawIOBase):
    """A byte stream of one HTTP(S) URL that reopens a dropped connection at the byte it reached."""

    def __init__(self, url: str, retries: int, backoff: float, timeout: float) -> None:
        self.url, self.retries, self.backoff, self.timeout = url, retries, backoff, timeout
        self.pos, self.size, self._resp = 0, None, None
        self._with_retries(self._open, reopen=False)

    def _open(self) -> None:
        if self._resp is not None:
            self._resp.close()
        headers = {"Range": f"bytes={self.pos}-"} if self.pos else {}
        resp = urllib.request.urlopen(urllib.request.Request(self.url, headers=headers), timeout=self.timeout)
        if self.pos and resp.status != 206:
            resp.close()
            raise ShardReadError(f"{self.url}: the server ignored a Range request (status {resp.status}), so a "
                                 f"read cannot resume at byte {self.pos}")
        if self.size is None:
            length = resp.headers.get("Content-Length")
            self.size = int(length) if length is not None else None
        self._resp = resp

    def _with_retries(self, work, reopen: bool = True):
        """`work()`, retried with backoff after a connection error (reopening at `pos` first when `reopen`)."""
        for attempt in range(self.retries + 1):
            try:
                return work()
            except ShardReadError:
                raise
            except urllib.error.HTTPError as err:
                if err.code < 500:  # 404, 403: retrying will not help
                    raise ShardReadError(f"{self.url}: HTTP {err.code} {err.reason}") from None
                last = err
            except (OSError, http.client.HTTPException) as err:
                last = err
            if attempt < self.retries:
                time.sleep(self.backoff * 2**attempt)
                if reopen:
                    try:
                        self._open()
                    except ShardReadError:
                        raise
                    except (OSError, http.client.HTTPException) as err:
                        last = err
        raise ShardReadError(f"{self.url}: read failed at byte {self.pos} after {self.retries} retries "
                             f"({type(last).__name__}: {last})")

    def readable(self) -> bool:
        return True

    def readinto(self, buffer) -> int:
        def once() -> int:
            n = self._resp.readinto(buffer)
            if n == 0 and len(buffer) and self.size is not None and self.pos < self.size:
                raise http.client.IncompleteRead(b"", self.size - self.pos)  # the body ended early: resume
            return n

        n = self._with_retries(once)
        self.pos += n
        return n

    def close(self) -> None:
        if self._resp is not None:
            self._resp.close()
        super().close()


class _PipeReader(io.RawIOBase):
    """stdout of a shell command; a non-zero exit at the end is a ShardReadError naming the command."""

    def __init__(self, command: str) -> None:
        self.command = command
        self._proc = subprocess.Popen(command, shell=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)

    def readable(self) -> bool:
        return True

    def readinto(self, buffer) -> int:
        n = self._proc.stdout.readinto(buffer)
        if n == 0 and len(buffer):
            self._check()
        return n

    def _check(self) -> None:
        code = self._proc.wait()
        if code != 0:
            err = self._proc.stderr.read().decode(errors="replace").strip().splitlines()
            raise ShardReadError(f"'{self.command}' exited with {code}" + (f": {err[-1]}" if err else ""))

    def close(self) -> None:
        if self._proc.poll() is None:
            self._proc.kill()
        self._proc.wait()
        self._proc.stdout.close()
        self._proc.stderr.close()
        super().close()


def _open_remote(url: str, retries: int | None, backoff: float | None, timeout: float | None) -> BinaryIO:
    """`url` opened for reading; None settings take the module's RETRIES, BACKOFF_S and TIMEOUT_S."""
    retries = RETRIES if retries is None else retries
    backoff = BACKOFF_S if backoff is None else backoff
    timeout = TIMEOUT_S if timeout is None else timeout
    if url.startswith(("http://", "https://")):
        return io.BufferedReader(_HTTPReader(url, retries, backoff, timeout), buffer_size=1 << 20)
    if url.startswith("pipe:"):
        return io.BufferedReader(_PipeReader(url[len("pipe:"):]), buffer_size=1 << 20)
    scheme = url.split("://", 1)[0]
    try:
        import fsspec
    except ImportError:
        raise ShardReadError(f"{url}: {scheme}:// needs fsspec and its {scheme} backend "
                             f"(pip install fsspec {'s3fs' if scheme == 's3' else 'gcsfs'})") from None
    try:
        return fsspec.open(url, "rb").open()
    except (ImportError, ValueError) as err:
        raise ShardReadError(f"{url}: {err}") from None
    except OSError as err:
        raise ShardReadError(f"{url}: {type(err).__name__}: {err}") from None


def local_copy(url: str, cache_dir: str | os.PathLike, retries: int | None = None, backoff: float | None = None,
               timeout: float | None = None) -> Path:
    """The local copy of `url` in `cache_dir`, downloaded first if absent (temporary name, then rename)."""
    key = hashlib.sha256(url.encode()).hexdigest()[:16]
    path = Path(cache_dir) / f"{key}-{Path(shlex.split(url)[-1] if url.startswith('pipe:') else url).name}"
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            with _open_remote(url, retries, backoff, timeout) as src, open(tmp, "wb") as dst:
                while chunk := src.read(1 << 20):
                    dst.write(chunk)
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
    return path


def open_shard(url: str, cache_dir: str | os.PathLike | None = None, retries: int | None = None,
               backoff: float | None = None, timeout: float | None = None) -> BinaryIO:
    """A binary stream of shard `url` (local path or URL, see the module doc); with `cache_dir`, a remote shard
    is read from its local copy there."""
    if not is_remote(url):
        return open(url, "rb")
    if cache_dir is not None:
        return open(local_copy(url, cache_dir, retries, backoff, timeout), "rb")
    return _open_remote(url, retries, backoff, timeout)


def read_bytes(url: str, retries: int | None = None, backoff: float | None = None,
               timeout: float | None = None) -> bytes:
    """The whole content of `url` (e.g. a remote manifest.json)."""
    with _open_remote(url, retries, backoff, timeout) as f:
        return f.read()
