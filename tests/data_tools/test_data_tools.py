"""Tests of data_tools: MetaWorld demo generation, shard writing, manifest, inspect and validate."""

from __future__ import annotations

import io
import json
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import numpy as np
import pytest
import webdataset as wds

from data_tools.cli import main
from data_tools.inspect_tools import validate_dataset
from data_tools.metaworld_gen import generate_metaworld
from data_tools.shards import Episode, compute_stats, load_manifest, shard_paths, write_dataset
from dit_policy.envs import metaworld_env as mw

TASKS = ["reach-v3", "drawer-close-v3"]
EPISODES = 2
REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("mw") / "mt10_tiny"
    generate_metaworld(
        out, episodes_per_task=EPISODES, workers=1, seed=0, episodes_per_shard=3, progress=False, tasks=TASKS
    )
    return out


def _read_all(root: Path) -> list[dict]:
    return list(wds.WebDataset(shard_paths(root), shardshuffle=False).decode())


def _expert_episode(task: str, episode: int, extra_steps: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Independent re-implementation of one recorded expert episode."""
    env, expert = mw.make_env(task), mw.make_expert(task)
    obs = mw.reset(env, mw.episode_seed("train", 0, task, episode))
    states, actions, success_at = [], [], None
    for t in range(mw.MAX_EPISODE_STEPS):
        action = np.clip(expert.get_action(obs), -1, 1).astype(np.float32)
        states.append(obs)
        actions.append(action)
        obs, success = mw.step(env, action)
        if success and success_at is None:
            success_at = t
        if success_at is not None and t == success_at + extra_steps:
            break
    assert success_at is not None
    return np.stack(states), np.stack(actions)


def test_roundtrip_plain_webdataset(dataset: Path) -> None:
    manifest = load_manifest(dataset)
    samples = _read_all(dataset)
    assert len(samples) == len(TASKS) * EPISODES == manifest["num_episodes"]
    keys = [s["__key__"] for s in samples]
    assert len(set(keys)) == len(keys)
    by_task: dict[str, list[dict]] = {}
    for s in samples:
        meta, state, action = s["meta.json"], s["state.npy"], s["action.npy"]
        assert s["__key__"] == f"{meta['task']}__{meta['episode']:05d}"
        assert state.dtype == np.float32 and action.dtype == np.float32
        assert state.shape == (meta["length"], 39) and action.shape == (meta["length"], 4)
        assert np.abs(action).max() <= 1.0
        assert meta["segments"] == [{"start": 0, "end": meta["length"], "instruction": meta["instruction"]}]
        assert meta["embodiment"] == mw.EMBODIMENT["name"] and meta["dataset"] == "metaworld_mt10"
        assert meta["seed"] == mw.episode_seed("train", 0, meta["task"], meta["episode"])
        train, heldout = mw.INSTRUCTIONS[meta["task"]]
        assert meta["instruction"] in train and meta["instruction"] not in heldout
        by_task.setdefault(meta["task"], []).append(s)
    for task, group in by_task.items():
        group.sort(key=lambda s: s["meta.json"]["episode"])
        assert [s["meta.json"]["instruction"] for s in group] == list(mw.INSTRUCTIONS[task][0][:EPISODES])
    # shards interleave tasks: every task's first episode comes before any task's second
    assert [s["meta.json"]["task"] for s in samples[: len(TASKS)]] == TASKS

    first = next(s for s in samples if s["__key__"] == "reach-v3__00000")
    state, action = _expert_episode("reach-v3", 0)
    np.testing.assert_array_equal(first["state.npy"], state)
    np.testing.assert_array_equal(first["action.npy"], action)


def test_manifest_consistent(dataset: Path) -> None:
    manifest = load_manifest(dataset)
    samples = _read_all(dataset)
    states = np.concatenate([s["state.npy"] for s in samples]).astype(np.float64)
    actions = np.concatenate([s["action.npy"] for s in samples]).astype(np.float64)
    assert manifest["num_frames"] == len(states) == sum(sh["frames"] for sh in manifest["shards"])
    assert [sh["episodes"] for sh in manifest["shards"]] == [3, 1]
    assert [sh["path"] for sh in manifest["shards"]] == ["shard-000000.tar", "shard-000001.tar"]
    assert sorted(p.name for p in dataset.iterdir()) == [
        "manifest.json",
        "shard-000000.tar",
        "shard-000001.tar",
    ]
    np.testing.assert_allclose(manifest["stats"]["state"]["mean"], states.mean(0), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(manifest["stats"]["action"]["std"], actions.std(0), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(manifest["stats"]["action"]["q99"], np.quantile(actions, 0.99, axis=0))
    assert manifest["embodiment"] == mw.EMBODIMENT and manifest["tasks"] == TASKS
    assert manifest["instructions"]["reach-v3"]["heldout"] == list(mw.INSTRUCTIONS["reach-v3"][1])
    prov = manifest["provenance"]
    assert prov["generator"] == "data_tools.metaworld_gen" and prov["seed"] == 0
    assert prov["episodes_per_task"] == EPISODES and set(prov["failed_episodes"]) == set(TASKS)
    assert prov["metaworld_version"] and prov["created"].endswith("+00:00")


def test_workers_do_not_change_output(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "w2"
    generate_metaworld(
        out, episodes_per_task=EPISODES, workers=2, seed=0, episodes_per_shard=3, progress=False, tasks=TASKS
    )
    for a, b in zip(_read_all(dataset), _read_all(out), strict=True):
        assert a["__key__"] == b["__key__"] and a["meta.json"] == b["meta.json"]
        assert a["state.npy"].tobytes() == b["state.npy"].tobytes()
        assert a["action.npy"].tobytes() == b["action.npy"].tobytes()
    for name in ("shard-000000.tar", "shard-000001.tar"):  # fixed tar mtime: byte-identical shards
        assert (dataset / name).read_bytes() == (out / name).read_bytes()


def test_compute_stats_matches_numpy() -> None:
    rng = np.random.default_rng(0)
    arrays = [rng.normal(size=(n, 5)).astype(np.float32) for n in (3, 17, 40)]
    x = np.concatenate(arrays).astype(np.float64)
    stats = compute_stats(arrays)
    expected = {
        "mean": x.mean(0),
        "std": x.std(0),
        "min": x.min(0),
        "max": x.max(0),
        "q01": np.quantile(x, 0.01, axis=0),
        "q99": np.quantile(x, 0.99, axis=0),
    }
    assert set(stats) == set(expected)
    for k, v in expected.items():
        assert all(isinstance(f, float) for f in stats[k])
        np.testing.assert_allclose(stats[k], v, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError):
        compute_stats([])
    with pytest.raises(ValueError):
        compute_stats([np.zeros((2, 3)), np.zeros((2, 4))])


def test_validate_good_dataset(dataset: Path, capsys) -> None:
    report = validate_dataset(dataset)
    assert report.ok, report.problems
    assert (report.episodes, report.shards) == (len(TASKS) * EPISODES, 2)
    assert main(["validate", str(dataset)]) == 0
    assert "OK" in capsys.readouterr().out


def _rewrite_member(shard: Path, member_name: str, data: bytes) -> None:
    with tarfile.open(shard) as tf:
        members = [(m, tf.extractfile(m).read()) for m in tf.getmembers()]
    assert member_name in [m.name for m, _ in members]
    with tarfile.open(shard, "w") as tf:
        for m, content in members:
            content = data if m.name == member_name else content
            m.size = len(content)
            tf.addfile(m, io.BytesIO(content))


def test_validate_reports_corrupt_sample(dataset: Path, tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad"
    shutil.copytree(dataset, bad)
    victim = _read_all(dataset)[1]["__key__"]
    _rewrite_member(bad / "shard-000000.tar", f"{victim}.state.npy", b"\x93NUMPY garbage")
    report = validate_dataset(bad)
    assert not report.ok
    assert any(victim in where and "state.npy" in reason for where, reason in report.problems)
    with pytest.raises(SystemExit) as exc:
        main(["validate", str(bad)])
    assert exc.value.code == 1
    out = capsys.readouterr().out
    assert f"sample {victim}" in out and "problem" in out


def test_validate_reports_truncated_shard(dataset: Path, tmp_path: Path, capsys) -> None:
    bad = tmp_path / "trunc"
    shutil.copytree(dataset, bad)
    shard = bad / "shard-000000.tar"
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2 + 100])
    report = validate_dataset(bad)
    assert not report.ok and any(where.startswith("shard-000000.tar") for where, _ in report.problems)
    (bad / "shard-000001.tar").write_bytes(b"this is not a tar file" * 10)
    with pytest.raises(SystemExit) as exc:
        main(["validate", str(bad)])
    assert exc.value.code == 1
    assert "shard-000001.tar: unreadable tar" in capsys.readouterr().out


def test_load_manifest_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="dit-data generate"):
        load_manifest(tmp_path / "nothing")
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(ValueError, match="manifest.json"):
        load_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps({"format_version": 1}))
    with pytest.raises(ValueError, match="lacks required keys"):
        load_manifest(tmp_path)


def _toy_episode(key: str, length: int = 4, state_dim: int = 39) -> Episode:
    meta = {
        "dataset": "toy",
        "embodiment": "sawyer_metaworld",
        "task": "t",
        "instruction": "do it",
        "segments": [{"start": 0, "end": length, "instruction": "do it"}],
        "fps": 80,
    }
    return Episode(key, meta, np.ones((length, state_dim), np.float32), np.zeros((length, 4), np.float32))


def _write_toy(out: Path, episodes, overwrite: bool = False) -> dict:
    return write_dataset(
        out,
        episodes,
        embodiment=mw.EMBODIMENT,
        dataset_name="toy",
        tasks=["t"],
        instructions={"t": {"train": ["do it"], "heldout": []}},
        provenance={},
        episodes_per_shard=2,
        overwrite=overwrite,
    )


def test_write_is_atomic_and_refuses_overwrite(tmp_path: Path) -> None:
    out = tmp_path / "toy"

    def failing():
        yield _toy_episode("a")
        raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError):
        _write_toy(out, failing())
    assert list(tmp_path.iterdir()) == []  # neither a half dataset nor a temp dir is left behind
    with pytest.raises(ValueError, match="episode b"):
        _write_toy(out, [_toy_episode("a"), _toy_episode("b", state_dim=7)])
    assert list(tmp_path.iterdir()) == []

    manifest = _write_toy(out, [_toy_episode(k) for k in "abc"])
    assert manifest["num_episodes"] == 3 and len(manifest["shards"]) == 2
    assert validate_dataset(out).ok
    with pytest.raises(FileExistsError, match="--overwrite"):
        _write_toy(out, [_toy_episode("z")])
    with pytest.raises(FileExistsError):
        generate_metaworld(out, episodes_per_task=1, progress=False, tasks=["reach-v3"])
    assert load_manifest(out)["num_episodes"] == 3  # untouched
    assert _write_toy(out, [_toy_episode("z")], overwrite=True)["num_episodes"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["toy"]


def test_cli_inspect_subprocess(dataset: Path, tmp_path: Path) -> None:
    cmd = [sys.executable, "-m", "data_tools.cli", "inspect", str(dataset)]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=60)
    assert res.returncode == 0, res.stderr
    for text in (
        "metaworld_mt10",
        "sawyer_metaworld",
        *TASKS,
        "shard-000001.tar",
        "hand_x",
        "delta_x",
        mw.INSTRUCTIONS["reach-v3"][1][0],
    ):
        assert text in res.stdout
    missing = [sys.executable, "-m", "data_tools.cli", "inspect", str(tmp_path / "nope")]
    res = subprocess.run(missing, capture_output=True, text=True, cwd=REPO, timeout=60)
    assert res.returncode != 0 and "Traceback" not in res.stderr
    assert res.stderr.strip().startswith("dit-data: error: no dataset at") and "\n" not in res.stderr.strip()


def test_cli_generate_rejects_bad_args(tmp_path: Path, capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main(
            [
                "generate",
                "metaworld",
                "--suite",
                "mt99",
                "--episodes-per-task",
                "1",
                "--out",
                str(tmp_path / "x"),
            ]
        )
    assert "dit-data: error: unknown MetaWorld suite" in str(exc.value.code)
    with pytest.raises(SystemExit) as exc:
        main(["generate", "metaworld", "--episodes-per-task", "0", "--out", str(tmp_path / "x")])
    assert exc.value.code == 2 and "must be >= 1" in capsys.readouterr().err
    # the generator's own options: flags and KEY=VALUE both go through its Options dataclass, one line each
    for extra, key in ((["--extra-steps", "-1"], "extra_steps"), (["extra_steps=-1"], "extra_steps"),
                       (["oracle=markov"], "oracle")):  # oracle is an ogbench option, not a metaworld one
        with pytest.raises(SystemExit) as exc:
            main(["generate", "metaworld", "--episodes-per-task", "1", "--out", str(tmp_path / "x"), *extra])
        assert str(exc.value.code).startswith(f"dit-data: error: config key 'data.generate.options.{key}'")
    assert not (tmp_path / "x").exists()


def test_cli_generate_from_config_runs_the_training_jobs_generation(tmp_path: Path, capsys) -> None:
    """`dit-data generate from-config` builds the same GenerateConfig train.py does (the config, then dotlist
    overrides, checked once) and writes what ensure_datasets would: here 1 episode of each of debug.yaml's
    2 tasks, like generate_metaworld with those options."""
    config = str(Path(__file__).resolve().parents[2] / "configs" / "debug.yaml")
    out = tmp_path / "gen"
    main(["generate", "from-config", "--config", config, "--out", str(out), "data.generate.episodes_per_task=1",
          "data.generate.workers=1"])
    assert "wrote 2 metaworld episodes" in capsys.readouterr().out
    made = load_manifest(out)
    same = generate_metaworld(tmp_path / "direct", suite="mt10", episodes_per_task=1, workers=1, seed=0,
                              tasks=["reach-v3", "drawer-close-v3"], progress=False)
    assert made["num_episodes"] == same["num_episodes"] == 2 and made["num_frames"] == same["num_frames"]
    assert made["stats"] == same["stats"]
    for bad, message in (([], "already holds a dataset"),
                         (["data.generate.episodes_per_task=0"], "'data.generate.episodes_per_task': must be >= 1"),
                         (["data.generate.nope=1"], "'data.generate.nope'")):
        target = out if not bad else tmp_path / "bad"
        with pytest.raises(SystemExit) as exc:
            main(["generate", "from-config", "--config", config, "--out", str(target), *bad])
        assert str(exc.value.code).startswith("dit-data: error:") and message in str(exc.value.code), exc.value.code
    assert not (tmp_path / "bad").exists()
