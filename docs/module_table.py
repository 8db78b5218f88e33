"""Print the module table of docs/architecture.md: each source module, its length, and the first
paragraph of its docstring (``python docs/module_table.py``, from the project root)."""

import ast
import pathlib

for package in ("encoders", "vehicles", "mission_server", "sitl_stubs"):
    for path in sorted(pathlib.Path(package).rglob("*.py")):
        if path.name == "__init__.py":
            continue
        text = path.read_text()
        doc = ast.get_docstring(ast.parse(text)) or ""
        first = " ".join(doc.strip().split("\n\n")[0].split())
        if len(first) > 160:
            first = first[:157].rsplit(" ", 1)[0] + " ..."
        print(f"| `{path}` | {len(text.splitlines())} | {first.replace('|', '/')} |")
