"""README.md and docs/ name no folder of one machine (a home, temporary or work folder): a reader's
machine has none of them, so a path is written relative to the repository, as the commands
write it."""
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = ["README.md"] + sorted(str(p.relative_to(ROOT)) for p in (ROOT / "docs").glob("*") if p.suffix in (".md", ".svg"))
MACHINE_PATH = re.compile(r"(?<![\w.~/-])/(?:root|home|tmp|work|Users|private/var|var/folders|mnt)(?![\w.-])"
                          r"|(?<![\w/])~/"  # a home
                          r"|(?<!\w)[A-Za-z]:\\")  # a Windows drive


def machine_paths(text: str) -> list[str]:
    """Each absolute path of a machine in `text`, up to the next space, quote or bracket, without
    the punctuation that ends a sentence or a list item."""
    return [re.match(r"[^\s`'\"()<>\[\]]*", text[m.start():]).group().rstrip(".,;:")
            for m in MACHINE_PATH.finditer(text)]


def test_machine_paths_are_told_from_paths_in_the_repository():
    assert machine_paths("the baseline checkpoint /work/fresh/runs/peract/checkpoint.pt without") == [
        "/work/fresh/runs/peract/checkpoint.pt"]
    assert machine_paths("in `/tmp/sgf_x/out`, ~/.cache/demos, /root, /home/a/b, /Users/a and C:\\sgf") == [
        "/tmp/sgf_x/out", "~/.cache/demos", "/root", "/home/a/b", "/Users/a", "C:\\sgf"]
    assert machine_paths("runs/peract/checkpoint.pt, cache/tmp/x, docs/work/y.md, https://example.org/home/x, "
                         "a/b/c, m/s, 1/2 the roots") == []


@pytest.mark.parametrize("doc", DOCS)
def test_a_doc_names_no_absolute_path_of_a_machine(doc):
    found = [f"{doc}:{n}: {path}" for n, line in enumerate((ROOT / doc).read_text().splitlines(), 1)
             for path in machine_paths(line)]
    assert not found, "\n".join(found)
