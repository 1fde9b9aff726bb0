#!/usr/bin/env python3
"""The include graph follows the layer diagram of docs/ARCHITECTURE.md: no arrow up, no cycle.

Every source and header of the product (not tests/, bench/, fuzz/, which may use anything) is given
its layer by its folder; every `#include "acequia/<part>/..."` names the layer of the header it
reads. A file may include its own layer and the layers listed for it below, nothing else. The
table is the diagram: change one, change the other.

Usage: include_layers.py [repo root]     exit 0 when the graph holds, 1 with every offending line.
       include_layers.py --self-test     checks that the checker finds an arrow up and a cycle.
"""
import os
import re
import sys

# Folder of a file -> its layer. Longest prefix wins.
FOLDERS = {
    "control/offline/": "offline",
    "control/": "control",
    "hal/": "hal",
    "sim_hal/": "sim_hal",
    "formats/": "formats",
    "firmware/loop/": "loop",
    "firmware/runtime/": "runtime",
    "firmware/app/": "application",
    "firmware/apps/": "field_apps",
    "firmware/sitl/": "sitl",
    "tools/": "tools",
    "rig/": "rig",
}
# `#include "acequia/<part>/..."` -> the layer that header belongs to.
HEADERS = {
    "control": "control",
    "offline": "offline",
    "hal": "hal",
    "sim_hal": "sim_hal",
    "formats": "formats",
    "loop": "loop",
    "runtime": "runtime",
    "app": "application",
    "sitl": "sitl",
    "sim": "tools",
}
# What each layer may include besides itself (the arrows of docs/ARCHITECTURE.md, drawn downwards).
ALLOWED = {
    "control": set(),
    "offline": {"control"},
    "hal": {"control"},
    "sim_hal": {"hal", "control"},
    "formats": {"control", "hal", "offline", "sim_hal"},
    "loop": {"hal", "control"},
    "runtime": {"loop", "formats", "hal", "control"},
    "application": {"runtime", "loop", "formats", "hal", "control"},
    # The field binary's own sources: no simulator, no designer.
    "field_apps": {"application", "runtime", "loop", "formats", "hal", "control"},
    "sitl": {"application", "runtime", "loop", "formats", "sim_hal", "hal", "control"},
    "tools": {"offline", "formats", "loop", "sim_hal", "hal", "control"},
    "rig": {"formats", "sim_hal", "hal", "control"},
}
INCLUDE = re.compile(r'^\s*#\s*include\s*[<"]acequia/([A-Za-z0-9_.]+)(/?)')
SOURCE = (".cpp", ".hpp", ".h", ".cc")


def layer_of(rel):
    best = None
    for prefix, layer in FOLDERS.items():
        if rel.startswith(prefix) and (best is None or len(prefix) > len(best[0])):
            best = (prefix, layer)
    return best[1] if best else None


def edges(root):
    """(file, line number, from layer, to layer or None for an unknown part, part)."""
    for top in sorted({p.split("/")[0] for p in FOLDERS}):
        for d, dirs, files in os.walk(os.path.join(root, top)):
            dirs[:] = sorted(x for x in dirs if x != "build")
            for name in sorted(files):
                if not name.endswith(SOURCE):
                    continue
                path = os.path.join(d, name)
                rel = os.path.relpath(path, root).replace(os.sep, "/")
                src = layer_of(rel)
                with open(path, encoding="utf-8", errors="replace") as f:
                    for n, line in enumerate(f, 1):
                        m = INCLUDE.match(line)
                        if m:  # acequia/<part>/x.hpp; a header right under acequia/ has no layer
                            part = m.group(1) if m.group(2) else m.group(1) + " (no part)"
                            yield rel, n, src, HEADERS.get(part), part


def cycle(graph):
    """A cycle among layers in the include graph, or None."""
    state = {}

    def visit(v, path):
        state[v] = 1
        for w in sorted(graph.get(v, ())):
            if state.get(w) == 1:
                return path[path.index(w):] + [w] if w in path else [v, w]
            if state.get(w) is None:
                c = visit(w, path + [w])
                if c:
                    return c
        state[v] = 2
        return None

    for v in sorted(graph):
        if state.get(v) is None:
            c = visit(v, [v])
            if c:
                return c
    return None


def check(root):
    problems = []
    graph = {}
    count = 0
    for rel, n, src, dst, part in edges(root):
        count += 1
        if dst is None:
            problems.append(f"{rel}:{n}: includes acequia/{part}, a part the layer table does not know")
            continue
        if dst != src:
            graph.setdefault(src, set()).add(dst)
            if dst not in ALLOWED[src]:
                problems.append(f"{rel}:{n}: layer {src} includes {dst} (acequia/{part}/), "
                                f"an arrow the diagram does not have")
    c = cycle(graph)
    if c:
        problems.append("cycle among layers: " + " -> ".join(c))
    return count, graph, problems


def self_test():
    import tempfile
    with tempfile.TemporaryDirectory() as t:
        def put(rel, text):
            p = os.path.join(t, rel)
            os.makedirs(os.path.dirname(p), exist_ok=True)
            with open(p, "w") as f:
                f.write(text)
        put("control/src/a.cpp", '#include "acequia/control/x.hpp"\n')
        put("hal/src/b.cpp", '#include "acequia/control/x.hpp"\n')
        _, _, p = check(t)
        assert p == [], p
        put("control/src/c.cpp", '#include "acequia/runtime/y.hpp"\n')  # an arrow up
        _, _, p = check(t)
        assert any("layer control includes runtime" in x for x in p), p
        put("control/src/c.cpp", '#include "acequia/hal/y.hpp"\n')  # control <-> hal: a cycle
        _, _, p = check(t)
        assert any("layer control includes hal" in x for x in p), p
        assert any(x.startswith("cycle among layers") for x in p), p
        put("control/src/c.cpp", '#include "acequia/nowhere/y.hpp"\n')
        _, _, p = check(t)
        assert any("does not know" in x for x in p), p
        put("control/src/c.cpp", '#include "acequia/loose.hpp"\n')
        _, _, p = check(t)
        assert any("does not know" in x for x in p), p
    print("include_layers: self-test passed (an arrow up, a cycle and an unknown part are found)")
    return 0


def main():
    if len(sys.argv) > 1 and sys.argv[1] == "--self-test":
        return self_test()
    root = sys.argv[1] if len(sys.argv) > 1 else os.path.join(os.path.dirname(__file__), "..")
    count, graph, problems = check(root)
    for p in problems:
        print(p)
    arrows = sum(len(v) for v in graph.values())
    if problems:
        print(f"include_layers: {len(problems)} problem(s) in {count} includes")
        return 1
    print(f"include_layers: {count} includes, {arrows} arrows between {len(graph)} layers, "
          "none up, no cycle")
    for src in sorted(graph):
        print(f"  {src} -> {', '.join(sorted(graph[src]))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
