#!/usr/bin/env python3
"""Print the packages that only the viewer needs, as Cargo.toml's [profile.dev.package] lines.

They are built at opt-level 0 in dev and test builds (rerun's tree, ~260 crates, is half of a
cold build's crates and none of the tests' heavy loops). Rerun after changing dependencies and
paste the output over the list at the end of Cargo.toml. Needs a built target/debug.
"""
import json, os, subprocess

meta = json.loads(subprocess.check_output(["cargo", "metadata", "--format-version", "1"]))
nodes = {n["id"]: n for n in meta["resolve"]["nodes"]}
packages = {p["id"]: p for p in meta["packages"]}
members = set(meta["workspace_members"])


def reach(roots):
    seen, stack = set(), list(roots)
    while stack:
        node = stack.pop()
        if node not in seen:
            seen.add(node)
            stack.extend(d["pkg"] for d in nodes[node]["deps"])
    return seen


def name(node):
    return packages[node]["name"]


viewer = [m for m in members if name(m) == "cairn-viewer"]
rest = [m for m in members if name(m) not in ("cairn-viewer", "cairn")]
only = reach(viewer) - reach(rest) - set(viewer)
built = {f.rsplit("-", 1)[0].replace("-", "_") for f in os.listdir("target/debug/.fingerprint")}
for package in sorted({name(n) for n in only if name(n).replace("-", "_") in built}):
    print(f"{package}.opt-level = 0")
