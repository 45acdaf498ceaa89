"""Layering check (docs/architecture.md, "Layout"): no import cycle among the project's modules, the library
`iarl/` never imports `services/`, and no module imports another module's private (`_name`) attribute.

Reads the source with `ast` (nothing is imported). `from pkg import sub` counts as importing `pkg.sub`.
Exit code 1 and one line per finding when something is wrong. Run: `python scripts/check_imports.py`.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOTS = ("iarl", "services")


def module_name(path: Path) -> str:
    return ".".join(path.with_suffix("").parts).removesuffix(".__init__")


def graph(root: Path) -> tuple[dict[str, set[str]], list[str]]:
    files = [p for r in ROOTS for p in (root / r).rglob("*.py")]
    names = {module_name(p.relative_to(root)) for p in files}
    deps: dict[str, set[str]] = {}
    private: list[str] = []
    for path in files:
        me = module_name(path.relative_to(root))
        mine: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                if node.module.split(".")[0] not in ROOTS:
                    continue
                for alias in node.names:
                    sub = f"{node.module}.{alias.name}"
                    if sub in names:
                        mine.add(sub)
                    else:
                        mine.add(node.module)
                        if alias.name.startswith("_"):
                            private.append(f"{me} imports the private {node.module}.{alias.name}")
            elif isinstance(node, ast.Import):
                mine |= {a.name for a in node.names if a.name.split(".")[0] in ROOTS}
        deps[me] = {d for d in mine if d != me}
    return deps, private


def cycles(deps: dict[str, set[str]]) -> list[list[str]]:
    found, done, stack = [], set(), []

    def visit(m: str) -> None:
        if m in stack:
            found.append(stack[stack.index(m) :] + [m])
            return
        if m in done:
            return
        stack.append(m)
        for d in sorted(deps.get(m, ())):
            # a package's __init__ importing its own submodules is how packages work, not a cycle
            if not d.startswith(m + "."):
                visit(d)
        stack.pop()
        done.add(m)

    for m in sorted(deps):
        visit(m)
    return found


def main() -> int:
    root = Path(__file__).resolve().parent.parent
    deps, private = graph(root)
    problems = [f"import cycle: {' -> '.join(c)}" for c in cycles(deps)]
    problems += [
        f"the library imports a service: {m} -> {d}"
        for m, ds in sorted(deps.items())
        if m.startswith("iarl")
        for d in sorted(ds)
        if d.startswith("services")
    ]
    problems += private
    for p in problems:
        print(p)
    print(f"{len(deps)} modules, {len(problems)} problems")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
