"""The README stays a user's page: short, with the two commands, a layout table that names every
module, and no internal issue numbers anywhere in the code or docs."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def test_readme_is_short_and_gives_the_two_commands():
    assert len(README.splitlines()) < 200
    assert "\n    bash scripts/demo.sh\n" in README and "\n    bash scripts/test.sh\n" in README


def test_the_layout_table_names_every_pipeline_module():
    layout = README.split("## Layout", 1)[1].split("\n## ", 1)[0]
    missing = [str(p.relative_to(ROOT)) for p in sorted((ROOT / "pipeline").glob("*/*.py"))
               if p.name != "__init__.py" and f"`{p.name}`" not in layout]
    assert not missing, f"README's layout table does not name {missing}"


def test_no_internal_issue_numbers_in_code_or_docs():
    pattern = re.compile(r"\bissues? #?\d+", re.IGNORECASE)
    found = []
    for folder in ("pipeline", "addon", "docs", "tests", "benchmarks", "scripts"):
        for path in (ROOT / folder).rglob("*"):
            if path.suffix in (".py", ".md", ".sh", ".toml") and "__pycache__" not in path.parts:
                for n, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
                    if pattern.search(line) and path.name != "test_docs.py":
                        found.append(f"{path.relative_to(ROOT)}:{n}")
    if pattern.search(README):
        found.append("README.md")
    assert not found, found
