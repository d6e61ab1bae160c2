"""Shards from anywhere (dit_policy/data/remote.py): a dataset served over HTTP by a loopback server this test
starts streams the same episodes as the local files, also when the server drops the connection mid-shard (the
read resumes with a Range request); a server that keeps dropping ends in an error naming the shard; pipe: roots,
the local cache and a remote manifest work; training runs from a URL root."""

from __future__ import annotations

import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest

from dit_policy.data import remote
from dit_policy.data.normalize import Normalizer
from dit_policy.data.remote import ShardReadError
from dit_policy.data.shard_format import load_manifest
from dit_policy.data.stream import EpisodeWindowStream, shard_urls


class Server:
    """A loopback HTTP server of `root`'s files with Range support. `drop_at`: the first `drops` responses of a
    file (whose path ends with `only`) that reach its byte `drop_at` close the connection there, mid-body;
    `ranges=False` ignores Range."""

    def __init__(self, root: Path, drop_at: int | None = None, drops: int = 1, ranges: bool = True,
                 only: str = "") -> None:
        self.root, self.drop_at, self.drops, self.ranges, self.only = root, drop_at, drops, ranges, only
        self.dropped: dict[str, int] = {}
        self.range_requests = 0
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args) -> None:  # quiet
                pass

            def do_GET(self) -> None:
                path = server.root / self.path.lstrip("/")
                if not path.is_file():
                    self.send_error(404)
                    return
                data = path.read_bytes()
                start = 0
                spec = self.headers.get("Range")
                if spec and server.ranges:
                    server.range_requests += 1
                    start = int(spec.split("=")[1].split("-")[0])
                    self.send_response(206)
                    self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
                else:
                    self.send_response(200)
                self.send_header("Content-Length", str(len(data) - start))
                self.end_headers()
                n = server.dropped.get(self.path, 0)
                cut = server.drop_at is not None and self.path.endswith(server.only) and n < server.drops
                if cut and start <= server.drop_at < len(data):
                    server.dropped[self.path] = n + 1
                    self.wfile.write(data[start:server.drop_at])  # then the connection closes
                    self.wfile.flush()
                    self.close_connection = True
                    return
                self.wfile.write(data[start:])

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self) -> Server:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture(autouse=True)
def fast_retries(monkeypatch):
    monkeypatch.setattr(remote, "BACKOFF_S", 0.01)
    monkeypatch.setattr(remote, "RETRIES", 3)


def _episodes(root: str, cache_dir: str | None = None) -> list[tuple[str, np.ndarray]]:
    """(window key, state) of every window of one pass over `root`, in stream order."""
    m = load_manifest(root)
    emb = m["embodiment"]
    stream = EpisodeWindowStream(shard_urls(root, m), Normalizer(emb["name"], m["stats"], "mean_std", "min_max"),
                                 emb["state_dim"],
                                 emb["action_dim"], 2, 4, batch_size=4, shuffle_buffer=1, resample=False,
                                 cache_dir=cache_dir)
    return [(w["key"], w["state"]) for w in stream.windows(0, 1)]


def _same(a, b) -> bool:
    return len(a) == len(b) and all(ka == kb and np.array_equal(sa, sb) for (ka, sa), (kb, sb) in zip(a, b))


def test_an_http_root_streams_what_the_local_files_hold(debug_data: Path) -> None:
    local = _episodes(str(debug_data))
    with Server(debug_data.parent) as server:
        root = f"{server.url}/{debug_data.name}"
        assert load_manifest(root) == load_manifest(debug_data)  # manifest and stats over HTTP
        assert _same(_episodes(root), local) and local


def test_a_connection_dropped_mid_shard_resumes_at_its_byte(debug_data: Path) -> None:
    local = _episodes(str(debug_data))
    with Server(debug_data.parent, drop_at=3000, drops=2) as server:
        assert _same(_episodes(f"{server.url}/{debug_data.name}"), local)  # nothing lost, nothing twice
        assert server.range_requests >= 2 * len(load_manifest(debug_data)["shards"])


def test_a_server_that_keeps_dropping_ends_in_an_error_naming_the_shard(debug_data: Path) -> None:
    with Server(debug_data.parent, drop_at=3000, drops=100, only=".tar") as server, \
            pytest.raises(ShardReadError, match=r"shard-000000\.tar: read failed at byte 3000 after 3 retries"):
        _episodes(f"{server.url}/{debug_data.name}")
    with Server(debug_data.parent, drop_at=3000, ranges=False, only=".tar") as server, \
            pytest.raises(ShardReadError, match="ignored a Range request"):
        _episodes(f"{server.url}/{debug_data.name}")


def test_a_missing_remote_dataset_is_named(debug_data: Path) -> None:
    with Server(debug_data.parent) as server, pytest.raises(FileNotFoundError, match="no dataset at .*HTTP 404"):
        load_manifest(f"{server.url}/nothing_here")


def test_the_cache_keeps_each_shard_once_read(debug_data: Path, tmp_path: Path) -> None:
    local = _episodes(str(debug_data))
    with Server(debug_data.parent) as server:
        root = f"{server.url}/{debug_data.name}"
        urls = shard_urls(root, load_manifest(root))
        assert _same(_episodes(root, cache_dir=str(tmp_path)), local)
    for url in urls:  # the server is gone: the copies are read
        assert remote.open_shard(url, tmp_path).read() == (debug_data / Path(url).name).read_bytes()
    assert not list(tmp_path.glob(".*.tmp"))


def test_a_pipe_root_reads_a_command_s_output(debug_data: Path) -> None:
    root = f"pipe:cat {debug_data}/"
    assert _same(_episodes(root), _episodes(str(debug_data)))
    with pytest.raises(ShardReadError, match="exited with 1"):
        remote.read_bytes(f"pipe:cat {debug_data}/no_such_file")


def test_training_runs_from_an_http_root(debug_data: Path, debug_overrides, tmp_path: Path) -> None:
    from dit_policy.config import load_config
    from dit_policy.training.loop import train
    from tests.conftest import REPO

    with Server(debug_data.parent, drop_at=5000) as server:
        over = [o for o in debug_overrides if not o.startswith("data.root=")]
        cfg = load_config(REPO / "configs" / "debug.yaml", [*over, f"data.root={server.url}/{debug_data.name}",
                                                            "train.steps=2", "train.threads=1", "name=http"])
        train(cfg)
    assert (tmp_path / "runs" / "http" / "checkpoints" / "last").exists()
