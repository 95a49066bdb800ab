"""Worker pools started from a script's top level without a main guard fail at once, with the fix in one line,
instead of a BrokenProcessPool from workers that re-ran the script."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest


def _run(tmp_path, body: str) -> subprocess.CompletedProcess:
    script = tmp_path / "user_script.py"
    script.write_text(textwrap.dedent(body))
    return subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300,
                          cwd=tmp_path)  # fmt: skip


def test_unguarded_collection_names_the_guard_before_any_worker_starts(tmp_path):
    r = _run(
        tmp_path,
        f"""
        from viola_rl.data.collect import collect_demos
        collect_demos("sorting", 2, {str(tmp_path / "demos.hdf5")!r}, workers=2, image_size=32)
    """,
    )
    assert r.returncode != 0
    last = r.stderr.strip().splitlines()[-1]
    assert "MissingMainGuard" in last and 'if __name__ == "__main__":' in last and "line 3" in last
    assert "BrokenProcessPool" not in r.stderr and not (tmp_path / "demos.hdf5").exists()


@pytest.mark.parametrize(
    "call",
    [
        'if __name__ == "__main__":\n    start()\n',
        'def main():\n    start()\n\nif "__main__" == __name__:\n    main()\n',
    ],
)
def test_a_guarded_call_passes(tmp_path, call):
    r = _run(tmp_path, "from viola_rl.processes import require_main_guard\n\n"
             "def start():\n    require_main_guard('pool(workers=2)')\n    print('started')\n\n" + call)  # fmt: skip
    assert r.returncode == 0 and r.stdout.strip() == "started", r.stderr


def test_calls_from_a_function_called_at_top_level_are_refused_too(tmp_path):
    r = _run(tmp_path, "from viola_rl.processes import require_main_guard\n\n"
             "def start():\n    require_main_guard('pool(workers=2)')\n\nstart()\n")  # fmt: skip
    assert r.returncode != 0 and "line 6" in r.stderr.strip().splitlines()[-1]


def test_python_c_and_imports_are_not_checked():
    r = subprocess.run([sys.executable, "-c", "from viola_rl.processes import require_main_guard as g; g('x')"],
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr
