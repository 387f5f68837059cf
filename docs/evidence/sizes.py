"""Largest modules and longest functions of a checkout, in lines (issue 9's size figures).

    python docs/evidence/sizes.py [ROOT]   # ROOT defaults to the checkout holding this file
"""
from __future__ import annotations

import ast
import sys
from pathlib import Path

root = Path(sys.argv[1] if len(sys.argv) > 1 else Path(__file__).resolve().parents[2])
mods, funcs = [], []
for f in sorted(root.glob("**/*.py")):
    rel = f.relative_to(root)
    if rel.parts[0] not in ("cspr_hil", "drivers", "sim") or ".venv" in rel.parts:
        continue
    text = f.read_text()
    mods.append((len(text.splitlines()), str(rel)))
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            funcs.append((node.end_lineno - node.lineno + 1, f"{rel}:{node.name}"))
mods.sort(reverse=True)
funcs.sort(reverse=True)
print(f"{len(mods)} modules, {sum(n for n, _ in mods)} lines")
print("largest modules:", ", ".join(f"{p} {n}" for n, p in mods[:5]))
print("longest functions:", ", ".join(f"{p} {n}" for n, p in funcs[:6]))
