"""Every ```python block of README.md and docs/*.md runs as written (issue 29).

Each block is written to a file and run as a script (``python snippet.py``) in a subprocess, in an empty
folder, with ``MUJOCO_GL=egl`` and a timeout. A block written as a REPL session (``>>>`` prompts) is also fed
line by line to an interactive console. Before a block runs, only the substitutions of :data:`SUBSTITUTIONS`
are applied: each shrinks a count (demos, training steps, episodes, steps per episode) and nothing else;
the files a block expects from an earlier step (:data:`PREPARED`) are made first with the library. The blocks
of docs/compose_encoder.md run with ``-W error`` (warnings are errors), followed by :data:`AFTER`, checks
that are not part of the doc (the block's own lines run first, unchanged): its composed policy fills a few
frames of a TorchRL Collector and its SAC loss reads them.

Blocks that take more than about a minute are in :data:`SLOW` (``pytest -m slow``); a fast check that
worker processes are only started under a main guard covers the quick tour in the default suite.
Signatures and pseudo-code belong in ```text fences, which are not run.
"""

from __future__ import annotations

import ast
import os
import re
import shutil
import subprocess
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOC_FILES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
FENCE = re.compile(r"^```python[ \t]*\n(.*?)^```[ \t]*$", re.MULTILINE | re.DOTALL)
HEADING = re.compile(r"^#+ (.+)$", re.MULTILINE)

# (regex, replacement, what it shrinks). Applied to every block; each must match at least one block.
SUBSTITUTIONS: list[tuple[str, str, str]] = [
    (r'collect_demos\("sorting", 50,', 'collect_demos("sorting", 2,', "demos: 50 -> 2"),
    (
        r"\.learn\(progress_bar=True\)",
        ".learn(total_steps=2, progress_bar=True)",
        "training steps: 4000 -> 2",
    ),
    (
        r", 50, initial_states=scenes\)",
        ", 1, initial_states=scenes, horizon=10)",
        "evaluation: 50 episodes -> 1, each cut at 10 steps (horizon 1000)",
    ),
]

# files a block expects from an earlier step -> the fixture that makes a small stand-in with the library
PREPARED: dict[str, str] = {"outputs/bc_sorting/cpu/model.pt": "tiny_model"}

# (file, section) -> why the block is slow; these run with `pytest -m slow`
QUICK_TOUR = ("README.md", "Quick tour")
SLOW: dict[tuple[str, str], str] = {
    QUICK_TOUR: "2 demos (2 workers), propose, train 2 steps, evaluate: ~3 min on 2 busy cores",
}

# files whose blocks run with warnings as errors
WARNINGS_AS_ERRORS = {"docs/compose_encoder.md"}

# (file, section) -> checks run after the block, in the same script (not part of the doc)
AFTER: dict[tuple[str, str], str] = {
    ("docs/compose_encoder.md", "Using VIOLA's encoder inside another agent"): """
        import warnings

        import torch
        from torchrl.objectives import SoftUpdate
        from viola_rl.modules.compose import add_next_embedding

        with warnings.catch_warnings():  # torchrl 0.15 warns about its own WeightUpdaterBase on import
            warnings.simplefilter("ignore", DeprecationWarning)
            from torchrl.collectors import Collector

        collector = Collector(env, policy, frames_per_batch=4, total_frames=4)
        batch = next(iter(collector))
        collector.shutdown()
        assert batch.get(EMBEDDING_KEY).shape == (4, cfg.embed_dim), batch
        add_next_embedding(batch, embed)
        SoftUpdate(loss, tau=0.005)
        out = loss(batch)
        assert all(torch.isfinite(v).all() for v in out.values()), out
        print("AFTER: done")
    """,
}

AFTER_DONE = "AFTER: done"  # the last line each AFTER prints

# library calls that start worker processes (viola_rl.processes.require_main_guard checks them)
WORKER_CALLS = {"collect_demos"}


@dataclass(frozen=True)
class Block:
    file: str  # relative to the repository
    line: int  # of the first code line
    section: str  # the nearest heading above the block
    code: str

    @property
    def id(self) -> str:
        return f"{self.file}:{self.line}"

    @property
    def repl(self) -> bool:
        return any(line.startswith(">>>") for line in self.code.splitlines())


def extract(text: str, file: str) -> list[Block]:
    blocks = []
    for match in FENCE.finditer(text):
        start = match.start(1)
        headings = [h.group(1).strip() for h in HEADING.finditer(text, 0, match.start())]
        blocks.append(Block(file, text.count("\n", 0, start) + 1, headings[-1] if headings else "", match[1]))
    return blocks


def doc_blocks() -> list[Block]:
    return [b for path in DOC_FILES for b in extract(path.read_text(), path.relative_to(REPO).as_posix())]


def session_lines(code: str) -> list[str]:
    """A REPL session's input lines: prompts (``>>> ``, ``... ``) stripped, output lines dropped."""
    lines = []
    for line in code.splitlines():
        if line.startswith((">>> ", "... ")) or line in (">>>", "..."):
            lines.append(line[4:])
    return lines


def script_source(code: str) -> str:
    """The block as a script (a REPL session's input lines)."""
    if not any(line.startswith(">>>") for line in code.splitlines()):
        return code
    return "".join(line + "\n" for line in session_lines(code))


def substitute(code: str) -> str:
    for pattern, replacement, _ in SUBSTITUTIONS:
        code = re.sub(pattern, replacement, code)
    return code


# an interactive console fed the block line by line, as typing it into `python` would; exits 1 on a traceback
REPL_RUNNER = """
import code, sys

if __name__ == "__main__":  # spawned workers import this file again
    console = code.InteractiveConsole({"__name__": "__main__"})
    failed = []
    show_tb, show_syntax = console.showtraceback, console.showsyntaxerror
    console.showtraceback = lambda: (failed.append(1), show_tb())
    console.showsyntaxerror = lambda *a, **k: (failed.append(1), show_syntax(*a, **k))
    for line in open(sys.argv[1]).read().splitlines() + [""]:
        console.push(line)
    sys.exit(1 if failed else 0)
"""


def run_python(args: list[str], cwd: Path, timeout: float) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl", "PYTHONUNBUFFERED": "1"}
    return subprocess.run(
        [sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
    )


def check(proc: subprocess.CompletedProcess, what: str) -> subprocess.CompletedProcess:
    assert proc.returncode == 0, (
        f"{what} failed (exit {proc.returncode})\n--- stdout (end)\n{proc.stdout[-3000:]}"
        f"\n--- stderr (end)\n{proc.stderr[-6000:]}"
    )
    return proc


def run_block(block: Block, cwd: Path, timeout: float = 600) -> None:
    source = substitute(script_source(block.code))
    after = AFTER.get((block.file, block.section))
    if after:
        source += "\n# ---- test_docs_snippets.AFTER: checks after the block, not part of the doc ----\n"
        source += textwrap.dedent(after)
    (cwd / "snippet.py").write_text(source)
    flags = ["-W", "error"] if block.file in WARNINGS_AS_ERRORS else []
    proc = check(run_python([*flags, "snippet.py"], cwd, timeout), f"{block.id} as a script")
    if after:
        assert AFTER_DONE in proc.stdout, f"{block.id}: the checks after the block did not finish"
    if block.repl:
        (cwd / "session.py").write_text(substitute(script_source(block.code)))
        (cwd / "repl_runner.py").write_text(REPL_RUNNER)
        check(run_python([*flags, "repl_runner.py", "session.py"], cwd, timeout), f"{block.id} in a REPL")


def _params() -> list:
    params = []
    for block in doc_blocks():
        marks = [pytest.mark.slow] if (block.file, block.section) in SLOW else []
        params.append(pytest.param(block, id=block.id, marks=marks))
    return params


# ------------------------------------------------------------------------------------------ prepared inputs
@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A VIOLA.save() file standing in for examples/bc_sorting.py's model: quick preset (32 px, K = 4, T = 3),
    trained 2 steps on a synthetic dataset."""
    from viola_rl import VIOLA
    from viola_rl.data import write_synthetic

    folder = tmp_path_factory.mktemp("tiny_model")
    dataset = write_synthetic(folder / "demos.hdf5", [12, 12], image_size=32, num_proposals=4)
    model = VIOLA("sorting", dataset=dataset, preset="quick", logger=None, log_dir=folder / "runs")
    model.learn(total_steps=2)
    return model.save(folder / "model.pt")


# ------------------------------------------------------------------------------------------ the blocks
@pytest.mark.parametrize("block", _params())
def test_doc_block_runs(block: Block, tmp_path: Path, request: pytest.FixtureRequest) -> None:
    for relative, fixture in PREPARED.items():
        if relative in block.code:
            target = tmp_path / relative
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(request.getfixturevalue(fixture), target)
    run_block(block, tmp_path)


# ------------------------------------------------------------------------------------------ fast checks
def test_blocks_were_found() -> None:
    blocks = doc_blocks()
    files = {b.file for b in blocks}
    assert {"README.md", "docs/compose_encoder.md", "docs/architecture.md"} <= files, files
    sections = {(b.file, b.section) for b in blocks}
    for key in (*SLOW, *AFTER):
        assert key in sections, f"{key} names no block; sections with blocks: {sorted(sections)}"


def test_every_substitution_shrinks_something() -> None:
    codes = [b.code for b in doc_blocks()]
    for pattern, _, what in SUBSTITUTIONS:
        assert any(re.search(pattern, c) for c in codes), (
            f"substitution {pattern!r} ({what}) matches no block"
        )
    for relative in PREPARED:
        assert any(relative in c for c in codes), f"prepared input {relative} is used by no block"


def _calls_outside_main_guard(code: str) -> list[tuple[str, int]]:
    from viola_rl.processes import _guarded_lines

    tree = ast.parse(code)
    spans = _guarded_lines(code)
    found = []
    for stmt in tree.body:
        if isinstance(stmt, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            continue
        for node in ast.walk(stmt):
            if isinstance(node, ast.Call):
                name = getattr(node.func, "id", getattr(node.func, "attr", None))
                if name in WORKER_CALLS and not any(a <= node.lineno <= b for a, b in spans):
                    found.append((name, node.lineno))
    return found


def test_worker_processes_start_only_under_a_main_guard() -> None:
    """A script that starts workers at module level crashes (MissingMainGuard); the quick tour runs in -m slow
    only, so this keeps its guard checked in the default suite."""
    for block in doc_blocks():
        bad = _calls_outside_main_guard(script_source(block.code))
        assert not bad, f"{block.id}: {bad} start worker processes outside `if __name__ == '__main__':`"
    assert _calls_outside_main_guard("from x import collect_demos\ncollect_demos('sorting', 2, 'd.hdf5')\n")


def test_a_broken_block_fails(tmp_path: Path) -> None:
    text = (
        "# Doc\n\n```python\nimport sys\nprint('ok')\n```\n\n```text\nnot python\n```\n\n"
        "## Broken\n```python\n1 / 0\n```\n\n## Session\n```python\n>>> x = 2\n>>> if x:\n...     y = 1 / 0\n```\n"
    )
    good, broken, session = extract(text, "docs/x.md")
    assert (good.line, broken.section, broken.line, session.repl) == (4, "Broken", 14, True)
    run_block(good, tmp_path)
    for block in (broken, session):
        with pytest.raises(AssertionError, match="ZeroDivisionError"):
            run_block(block, tmp_path)
    with pytest.raises(AssertionError, match=r"x\.md:18 in a REPL"):  # a script has __file__, a REPL not
        run_block(Block("docs/x.md", 18, "Session", ">>> print(__file__)\n__file__\n"), tmp_path)
