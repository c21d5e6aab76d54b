"""Every ```python block of docs/api/*.md runs (each page in a fresh interpreter), so the examples
cannot rot."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

PAGES = sorted((Path(__file__).parents[1] / "docs" / "api").glob("*.md"))


def test_every_layer_has_a_page():
    assert {p.stem for p in PAGES} >= {"twin", "env", "training", "evaluation", "search", "deployment"}


@pytest.mark.parametrize("page", PAGES, ids=[p.stem for p in PAGES])
def test_docs_examples_run(page, tmp_path):
    blocks = re.findall(r"```python\n(.*?)```", page.read_text(), flags=re.S)
    assert blocks, f"{page.name} has no python example"
    needs = {"deployment": ["asyncua"], "ecosystem": ["gymnasium", "gymnax"]}
    for module in needs.get(page.stem, []):
        pytest.importorskip(module)
    for i, code in enumerate(blocks):
        proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True,
                              timeout=300)
        assert proc.returncode == 0, f"{page.name} block {i + 1} failed:\n{proc.stderr[-3000:]}"
