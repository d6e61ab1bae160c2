"""Stream throughput from a loopback HTTP server against local files (JSON on stdout).

    python benchmarks/remote_stream.py [--data data/mt10] [--passes 2]

Serves the dataset's parent directory from a ThreadingHTTPServer on 127.0.0.1 (started here) and reads every
window of the dataset, one pass after another, through `EpisodeWindowStream` (one process, no shuffle) from:
the local files; the HTTP URL (streamed, `dit_policy.data.remote`); the HTTP URL with `data.cache_dir` (the
first pass downloads, later ones read the copies). Reports episodes/s, windows/s and MB/s per pass. Without
--data it writes a small MetaWorld dataset (4 tasks x 10 scripted episodes) into a temporary directory.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import tempfile
import threading
import time
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dit_policy.data.normalize import Normalizer  # noqa: E402
from dit_policy.data.shard_format import load_manifest  # noqa: E402
from dit_policy.data.stream import EpisodeWindowStream, shard_urls  # noqa: E402


class _Quiet(SimpleHTTPRequestHandler):
    def log_message(self, *args) -> None:
        pass


def one_pass(root: str, cache_dir: str | None) -> dict:
    m = load_manifest(root)
    emb = m["embodiment"]
    stream = EpisodeWindowStream(shard_urls(root, m), Normalizer(emb["name"], m["stats"], "mean_std", "min_max"),
                                 emb["state_dim"], emb["action_dim"], 1, 16, batch_size=256, shuffle_buffer=1,
                                 resample=False, cache_dir=cache_dir)
    t0 = time.perf_counter()
    windows = sum(1 for _ in stream.windows(0, 1))
    dt = time.perf_counter() - t0
    return {"s": round(dt, 3), "episodes_per_s": round(m["num_episodes"] / dt, 1),
            "windows_per_s": round(windows / dt, 1)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default=None, help="a local dataset dir (default: a small generated one)")
    p.add_argument("--passes", type=int, default=2)
    args = p.parse_args()
    tmp = tempfile.TemporaryDirectory()
    if args.data is None:
        from data_tools.metaworld_gen import generate_metaworld

        data = Path(tmp.name) / "mt4"
        generate_metaworld(data, suite="mt10", episodes_per_task=10, workers=2, seed=0,
                           tasks=["reach-v3", "push-v3", "drawer-open-v3", "button-press-topdown-v3"],
                           progress=False)
    else:
        data = Path(args.data).resolve()
    mb = sum(f.stat().st_size for f in data.glob("*.tar")) / 2**20
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(_Quiet, directory=str(data.parent)))
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{httpd.server_address[1]}/{data.name}"
    out = {"dataset": str(data), "shards_mb": round(mb, 2), "episodes": load_manifest(data)["num_episodes"]}
    cache = str(Path(tmp.name) / "cache")
    for name, root, cache_dir in (("local", str(data), None), ("http", url, None), ("http_cached", url, cache)):
        runs = [one_pass(root, cache_dir) for _ in range(args.passes)]
        for r in runs:
            r["mb_per_s"] = round(mb / r["s"], 1)
        out[name] = runs
    httpd.shutdown()
    out["http_vs_local"] = round(out["http"][-1]["s"] / out["local"][-1]["s"], 2)
    print(json.dumps(out, indent=2))
    tmp.cleanup()


if __name__ == "__main__":
    main()
