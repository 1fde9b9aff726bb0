#!/usr/bin/env python3
"""No source file of the product over 800 lines (issue 21: files a reader can hold).

Counts the lines of every .cpp/.hpp under the product's folders (not tests/, bench/, fuzz/) that git
knows, and fails naming each file over the limit. clang-tidy's readability-function-size (.clang-tidy)
holds functions to 120 lines.

Usage: file_sizes.py [repo root] [--limit N]
"""
import os
import subprocess
import sys

FOLDERS = ["control", "hal", "sim_hal", "formats", "firmware", "tools", "rig"]


def main(argv):
    root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
    limit = 800
    args = iter(argv)
    for a in args:
        if a == "--limit":
            limit = int(next(args))
        else:
            root = a
    files = subprocess.run(["git", "-C", root, "ls-files", "-co", "--exclude-standard", "--", *FOLDERS],
                           check=True, capture_output=True, text=True).stdout.split()
    files = [f for f in files if f.endswith((".cpp", ".hpp")) and os.path.exists(os.path.join(root, f))]
    if not files:
        print("file_sizes: no source files found (wrong root?)")
        return 1
    sizes = []
    for f in files:
        with open(os.path.join(root, f), encoding="utf-8", errors="replace") as fh:
            sizes.append((sum(1 for _ in fh), f))
    over = sorted((n, f) for n, f in sizes if n > limit)
    for n, f in over:
        print(f"{f}: {n} lines, more than {limit}")
    biggest = max(sizes)
    if over:
        print(f"file_sizes: {len(over)} of {len(files)} files over {limit} lines")
        return 1
    print(f"file_sizes: {len(files)} files, none over {limit} lines (largest {biggest[1]}, {biggest[0]})")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
