#!/usr/bin/env python3
"""Lists import circles between the modules of each crate and exits 1 if there is one.

A module's edges are the modules it names outside its tests (`crate::a::b`, `super::x`,
`self::x`, in `use` lines and in paths); an edge to an ancestor or a descendant (a parent using
its child or the reverse) is not a circle. Circles are the strongly connected components of more
than one module. Usage: scripts/import-circles.py (from anywhere in the workspace)."""
import os
import re
import sys

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
CRATES = ["shared/src", "actor/src", "learner/src", "coordinator/src", "src"]


def modules(src):
    """Module path (tuple) -> file, for every .rs file under src (lib.rs/main.rs = ())."""
    out = {}
    for dirpath, _, files in os.walk(src):
        for f in files:
            if not f.endswith(".rs"):
                continue
            rel = os.path.relpath(os.path.join(dirpath, f), src)
            parts = rel[:-3].split(os.sep)
            if parts[0] == "bin":
                continue
            if parts[-1] in ("mod", "lib", "main"):
                parts = parts[:-1]
            out[tuple(parts)] = os.path.join(dirpath, f)
    return out


def strip_tests(text):
    """The text before the first `#[cfg(test)]` item (tests sit at the end of each file)."""
    i = text.find("#[cfg(test)]")
    return text if i < 0 else text[:i]


def strip_comments(text):
    return re.sub(r"//[^\n]*", "", text)


def resolve(mods, here, path):
    """The longest module prefix of `path` (a tuple) that exists, or None."""
    for n in range(len(path), 0, -1):
        if path[:n] in mods:
            return path[:n]
    return None


def related(a, b):
    return a[: len(b)] == b or b[: len(a)] == a


def edges(mods):
    out = {m: set() for m in mods}
    for m, f in mods.items():
        text = strip_comments(strip_tests(open(f, encoding="utf-8").read()))
        # Expand `use crate::{a, b::c}` one level.
        refs = []
        for prefix, group in re.findall(r"\b(crate|super|self)::\{([^}]*)\}", text):
            for item in group.split(","):
                item = item.strip()
                if item:
                    refs.append((prefix, item.split(" as ")[0].strip()))
        for prefix, rest in re.findall(r"\b(crate|super|self)::((?:\w+::)*\w+)", text):
            refs.append((prefix, rest))
        for prefix, rest in refs:
            parts = tuple(p for p in rest.split("::") if p and p != "{")
            if prefix == "crate":
                base = ()
            elif prefix == "super":
                # A file module's `super` is its parent.
                base = m[:-1]
            else:
                base = m
            target = resolve(mods, m, base + parts)
            if target is not None and target != m and not related(m, target):
                out[m].add(target)
    return out


def sccs(graph):
    index, low, stack, on, result, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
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
            result.append(comp)

    sys.setrecursionlimit(10000)
    for v in graph:
        if v not in index:
            visit(v)
    return result


status = 0
for crate in CRATES:
    src = os.path.join(ROOT, crate)
    mods = modules(src)
    for comp in sccs(edges(mods)):
        if len(comp) > 1:
            names = sorted("::".join(c) or "(root)" for c in comp)
            print(f"import circle in {crate}: {' <-> '.join(names)}")
            status = 1
if status == 0:
    print("no import circles")
sys.exit(status)
