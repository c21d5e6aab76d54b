"""Every ```python block of docs/api/*.md runs, so the examples cannot rot.

A page's blocks run one after another in one fresh interpreter, each in a namespace of its own (a block
that uses a name only an earlier block defined fails), so a reader can paste any block alone; the page's
blocks share the interpreter's imports and JAX's caches, which the suite would otherwise pay once per block."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

PAGES = sorted((Path(__file__).parents[1] / "docs" / "api").glob("*.md"))

# Runs the blocks given as arguments (file paths) in order, each in a fresh namespace; on the first failure
# prints which block and its traceback, and exits 1.
RUNNER = """
import sys, traceback
for i, path in enumerate(sys.argv[1:], 1):
    code = open(path).read()
    try:
        exec(compile(code, f"<block {i}>", "exec"), {"__name__": "__main__"})
    except BaseException:
        print(f"block {i} failed:", file=sys.stderr)
        traceback.print_exc()
        sys.exit(1)
"""


def test_every_layer_has_a_page():
    assert {p.stem for p in PAGES} >= {"twin", "env", "training", "evaluation", "search", "deployment"}


@pytest.mark.parametrize("page", PAGES, ids=[p.stem for p in PAGES])
def test_docs_examples_run(page, tmp_path):
    blocks = re.findall(r"```python\n(.*?)```", page.read_text(), flags=re.S)
    assert blocks, f"{page.name} has no python example"
    needs = {"deployment": ["asyncua"], "ecosystem": ["gymnasium", "gymnax"]}
    for module in needs.get(page.stem, []):
        pytest.importorskip(module)
    files = []
    for i, code in enumerate(blocks, 1):
        files.append(tmp_path / f"block_{i}.py")
        files[-1].write_text(code)
    run = tmp_path / "run"
    run.mkdir()
    proc = subprocess.run([sys.executable, "-c", RUNNER, *map(str, files)], cwd=run, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, f"{page.name}: {proc.stderr[-3000:]}"
