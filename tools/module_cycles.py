#!/usr/bin/env python3
"""Import cycles between the modules of each crate, and files over a line budget.

A module `a` depends on `b` when a non-comment line of `a`'s file names `crate::b` (or
`super::b` from a sibling). Prints every cycle (strongly connected component of more than one
module) and every `.rs` file under `*/src/` over `--max-lines`; exits 1 if it found any
cycle. Run from the workspace root: `python3 tools/module_cycles.py`.
"""
import argparse
import pathlib
import re
import sys

CRATES = ["model", "sampler", "checkpoint", "wire", "deploy", "worker", "coordinator", "tests", "python"]


def module_of(src: pathlib.Path, f: pathlib.Path) -> str:
    rel = f.relative_to(src).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] in ("mod", "lib", "main"):
        parts = parts[:-1]
    return "::".join(parts) or "crate"


def deps(src: pathlib.Path, f: pathlib.Path, mods: set) -> set:
    me = module_of(src, f)
    out = set()
    parent = me.rsplit("::", 1)[0] if "::" in me else ""
    for line in f.read_text().splitlines():
        s = line.strip()
        if s.startswith("//"):
            continue
        for m in re.finditer(r"\bcrate::([A-Za-z_][A-Za-z0-9_]*(?:::[A-Za-z_][A-Za-z0-9_]*)*)", s):
            out.add(longest(m.group(1).split("::"), mods))
        for m in re.finditer(r"\bsuper::([A-Za-z_][A-Za-z0-9_]*(?:::[A-Za-z_][A-Za-z0-9_]*)*)", s):
            base = (parent.split("::") if parent else [])
            out.add(longest(base + m.group(1).split("::"), mods))
        # `use crate::{a, b::c}` groups
        m = re.search(r"\buse crate::\{(.*)", s)
        if m:
            for name in re.findall(r"([A-Za-z_][A-Za-z0-9_]*)(?:::|,|\}|$)", m.group(1)):
                out.add(longest([name], mods))
    out.discard(None)
    # a module depending on its own submodules or ancestors is structure, not a cycle
    return {d for d in out if d != me and not d.startswith(me + "::") and not me.startswith(d + "::")}


def longest(path, mods):
    for n in range(len(path), 0, -1):
        cand = "::".join(path[:n])
        if cand in mods:
            return cand
    return None


def sccs(graph):
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    sys.setrecursionlimit(10000)
    for v in graph:
        if v not in index:
            visit(v)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--max-lines", type=int, default=800)
    a = ap.parse_args()
    root = pathlib.Path(".")
    cycles = 0
    for crate in CRATES:
        src = root / crate / "src"
        if not src.is_dir():
            continue
        files = sorted(src.rglob("*.rs"))
        mods = {module_of(src, f) for f in files}
        graph = {module_of(src, f): deps(src, f, mods) for f in files}
        for comp in sccs(graph):
            cycles += 1
            print(f"cycle in {crate}: {' <-> '.join(comp)}")
        for f in files:
            n = sum(1 for _ in f.open())
            if n > a.max_lines:
                print(f"long file: {f} ({n} lines)")
    print(f"{cycles} import cycles")
    return 1 if cycles else 0


if __name__ == "__main__":
    sys.exit(main())
