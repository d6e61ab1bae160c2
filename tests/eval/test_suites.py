"""The suite seam: the registry (listing, lookup, unknown and duplicate names), every suite's eval seeds
disjoint from its demo seeds, backends handed to the runner as objects, lookup by name from dit-eval and
dit-data, and no import cycles among the eval / env / generator modules."""

from __future__ import annotations

import ast
import pickle
import subprocess
import sys
from pathlib import Path

import pytest

from dit_policy.envs.backend import EnvBackend
from dit_policy.eval import cli
from dit_policy.eval import suites as registry
from dit_policy.eval.runner import EnvPool
from dit_policy.eval.suite import Suite
from dit_policy.eval.suites import get_suite, list_suites, register_suite
from tests.conftest import REPO

NAMES = ("metaworld-mt10", "metaworld-wall3", "ogbench-scene", "pusht")


def test_registry_lists_the_suites_and_each_module_defines_its_own() -> None:
    names = list_suites()
    assert set(NAMES) <= set(names) and len(names) == len(set(names))
    assert registry.DEFAULT_SUITE == names[0]
    for name in names:
        suite = get_suite(name)
        assert isinstance(suite, Suite) and suite.name == name and get_suite(name) is suite
        tasks = suite.tasks()
        assert tasks and len(set(tasks)) == len(tasks) and suite.max_steps >= 1
        assert suite.embodiment["name"] and suite.embodiment["action_dim"] >= 1
        for task in tasks:
            train, heldout = suite.instructions(task)
            assert train and heldout and not set(train) & set(heldout), (name, task)
    assert len(get_suite("metaworld-mt10").tasks()) == 10 and get_suite("metaworld-wall3").max_steps == 300


def test_unknown_suite_error_lists_the_known_ones() -> None:
    with pytest.raises(ValueError, match=r"unknown suite 'libero-nope'") as err:
        get_suite("libero-nope")
    assert all(f"'{n}'" in str(err.value) for n in list_suites())
    with pytest.raises(SystemExit) as exit_:
        cli.main(["--policy", "expert", "--suite", "libero-nope"])
    msg = str(exit_.value.code)
    assert msg.startswith("dit-eval: error: unknown suite 'libero-nope'") and "metaworld-mt10" in msg


class _TinySuite(Suite):
    name = "tiny-test-suite"
    max_steps = 7
    embodiment = {"name": "tiny_robot", "action_dim": 1}

    def tasks(self) -> tuple[str, ...]:
        return ("a", "b")


def test_duplicate_names_are_refused_and_a_suite_object_registers(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(registry, "_REGISTRY", registry._REGISTRY.copy())
    monkeypatch.setattr(registry, "_LOADED", dict(registry._LOADED))
    for name in list_suites():
        with pytest.raises(ValueError, match=f"suite '{name}' is already registered"):
            register_suite(name, "some.other.module")
    register_suite("tiny-test-suite", _TinySuite())
    assert list_suites()[-1] == "tiny-test-suite" and get_suite("tiny-test-suite").resolve_tasks(["b"]) == ("b",)
    with pytest.raises(ValueError, match="already registered"):
        register_suite("tiny-test-suite", _TinySuite())
    with pytest.raises(ValueError, match="is named 'tiny-test-suite', not 'other'"):
        register_suite("other", _TinySuite())
    assert "tiny-test-suite" in cli.format_suites()
    register_suite("misnamed", "dit_policy.eval.suites.mt10")  # a module whose SUITE has another name
    with pytest.raises(ValueError, match="registered as 'misnamed'"):
        get_suite("misnamed")


@pytest.mark.parametrize("name", NAMES)
def test_eval_seeds_are_disjoint_from_demo_seeds(name: str) -> None:
    """Over the eval seeds a user can pick ([0, 99)) and a large range of demo seeds and episodes."""
    suite = get_suite(name)
    for task in suite.tasks():
        evals = {s for seed in (0, 1, 50, 98) for s in suite.eval_seeds(task, 500, seed)}
        demos = {s for seed in (0, 1, 50, 98) for s in suite.demo_seeds(task, 2000, seed)}
        assert len(evals) == 4 * 500 and len(demos) == 4 * 2000  # the functions give distinct seeds
        assert not evals & demos, (name, task, sorted(evals & demos)[:3])


def test_ogbench_chain_seeds_are_disjoint_from_demos_and_subtask_episodes() -> None:
    suite = get_suite("ogbench-scene")
    chains = {s for t in (1, 2, 3, 4, 5) for s in suite.chain_seeds(t, 500, 0)}
    subtasks = {s for t in suite.tasks() for s in suite.eval_seeds(t, 500, 0)}
    demos = set(suite.demo_seeds(suite.tasks()[0], 100_000, 0))
    assert len(chains) == 2500 and not chains & subtasks and not chains & demos


def test_backends_are_picklable_objects_and_the_pool_refuses_a_name() -> None:
    for name in list_suites():
        backend = get_suite(name).make_backend()
        assert isinstance(backend, EnvBackend)
        assert type(pickle.loads(pickle.dumps(backend))) is type(backend)
    with pytest.raises(TypeError, match="backend must be an env backend object"):
        EnvPool(1, backend="metaworld")  # type: ignore[arg-type]

    class Local:  # not importable by a worker process
        make_env = reset = step = make_renderer = staticmethod(lambda *a: None)

    with pytest.raises(TypeError, match="must be picklable"):
        EnvPool(1, backend=Local())


def test_list_suites_prints_every_suite(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.run(["--list-suites"]) == {}
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].split() == ["suite", "tasks", "max_steps", "embodiment"]
    rows = {line.split()[0]: line.split()[1:] for line in lines[1:]}
    assert set(rows) == set(list_suites())
    for name, (tasks, steps, robot) in rows.items():
        suite = get_suite(name)
        assert (int(tasks), int(steps), robot) == (len(suite.tasks()), suite.max_steps, suite.embodiment["name"])


def test_generate_by_suite_name_writes_what_the_source_with_the_suite_writes(tmp_path: Path) -> None:
    from data_tools.cli import main
    from data_tools.generate import generator_of

    assert generator_of("ogbench-scene")[1] == {"env": "scene"}
    common = ["--tasks", "reach-v3", "--episodes-per-task", "1", "--workers", "1", "--no-progress"]
    main(["generate", "metaworld-mt10", *common, "--out", str(tmp_path / "by_suite")])
    main(["generate", "metaworld", "--suite", "mt10", *common, "--out", str(tmp_path / "by_source")])
    a, b = tmp_path / "by_suite", tmp_path / "by_source"
    shards = sorted(p.name for p in a.glob("*.tar"))
    assert shards and shards == sorted(p.name for p in b.glob("*.tar"))
    for shard in shards:
        assert (a / shard).read_bytes() == (b / shard).read_bytes()
    import json

    ma, mb = (json.loads((d / "manifest.json").read_text()) for d in (a, b))
    assert ma["dataset"] == mb["dataset"] == "metaworld_mt10" and ma["provenance"]["suite"] == "mt10"
    with pytest.raises(SystemExit) as exc:  # the suite fixes --suite: the option is not offered
        main(["generate", "metaworld-mt10", "--suite", "wall3", *common, "--out", str(tmp_path / "x")])
    assert exc.value.code == 2


# --- no import cycles -----------------------------------------------------------------------------------

# the seam's packages, and the two places outside them that look suites up (lazy edges into other packages of
# dit_policy, e.g. models, are left out: their own structure is not this test's subject)
PACKAGES = ("dit_policy/eval", "dit_policy/envs", "data_tools", "dit_policy/config.py", "dit_policy/training/loop.py")


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        root = REPO / pkg
        for path in [root] if root.is_file() else sorted(root.rglob("*.py")):
            parts = list(path.relative_to(REPO).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _imports(path: Path) -> set[str]:
    """Modules `path` imports anywhere (at the top and inside functions; not under TYPE_CHECKING)."""
    tree = ast.parse(path.read_text())
    skip = {id(n) for node in tree.body if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)
            for n in ast.walk(node)}
    names: set[str] = set()
    for sub in ast.walk(tree):
        if id(sub) in skip:
            continue
        if isinstance(sub, ast.Import):
            names.update(a.name for a in sub.names)
        elif isinstance(sub, ast.ImportFrom) and sub.module and sub.level == 0:
            names.add(sub.module)
            names.update(f"{sub.module}.{a.name}" for a in sub.names)
    return names


def test_import_graph_has_no_cycles() -> None:
    """No cycle among the project's modules, counting lazy imports inside functions too (the old
    runner -> ogbench_suite -> suites -> runner cycle was one of those)."""
    modules = _modules()
    graph = {m: {n for n in _imports(p) if n in modules and n != m} for m, p in modules.items()}
    assert graph["dit_policy.eval.suites.mt10"] >= {"dit_policy.eval.suites.metaworld"}  # the parse sees imports
    state: dict[str, int] = {}  # 1: on the current path, 2: done

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for n in sorted(graph[m]):
            assert state.get(n) != 1, f"import cycle: {' -> '.join([*path, m, n])}"
            if n not in state:
                visit(n, [*path, m])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [])


def test_every_suite_module_imports_first_in_a_fresh_interpreter() -> None:
    """Each suite, registry, runner, backend and CLI module imported first (then all the others, in reverse)
    in a new process. (expert.py imports torch at the top: left out to keep this to seconds.)"""
    mods = [m for m in _modules() if m.startswith(("dit_policy.eval", "dit_policy.envs")) and "expert" not in m]
    mods += ["data_tools.generate", "data_tools.metaworld_gen", "data_tools.ogbench_gen"]
    code = "import importlib, sys\nfor m in sys.argv[1:]:\n    importlib.import_module(m)\n"
    for first in [m for m in mods if "suite" in m or "backend" in m or m.endswith(("runner", "cli"))]:
        order = [first, *[m for m in reversed(mods) if m != first]]
        res = subprocess.run([sys.executable, "-c", code, *order], capture_output=True, text=True, cwd=REPO,
                             timeout=120)
        assert res.returncode == 0, f"importing {first} first failed:\n{res.stderr[-2000:]}"
