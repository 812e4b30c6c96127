"""Mutants of the files a person hands the command lines (scene, site, overlay, IFC), each run
through the real command line in its own process, and what became of it.

``python -m tests.cli_fuzz [N]`` prints the counts; ``tests/test_fuzz.py`` runs it (a small
subset by default, >= 200 mutants in its slow test).  Every outcome must be an accepted valid
file (exit 0) or one clear line and exit 2; a traceback, a hang (past ``TIMEOUT_S``), a crash
(a signal) or an unclear ending (another exit status, several lines) is a failure.
"""

from __future__ import annotations

import copy
import json
import os
import random
import subprocess
import sys
import tempfile
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "samples"
TIMEOUT_S = 60.0
PY = sys.executable

# Values a careless or hostile hand puts where another was expected.
HOSTILE = [
    -1,
    0,
    -14,
    1e308,
    -1e308,
    1920.7,
    "1920",
    "false",
    True,
    False,
    None,
    [],
    {},
    "x" * 200_000,
    10**40,
    2**70,
    [[[[1]]]],
    {"bogus": 1},
    "",
    1e-300,
]
# Text put in place of a value in the file itself (what JSON cannot hold as a value above).
HOSTILE_TEXT = ["NaN", "-Infinity", "1e400", "9" * 100_000, "[" * 100_000, '"\\ud800"', "0x10"]


@dataclass
class Mutant:
    kind: str  # "scene", "site", "overlay", "ifc"
    how: str  # what was changed, for the report
    text: str


@dataclass
class Outcome:
    mutant: Mutant
    verdict: str  # "clean error", "accepted valid", "traceback", "hang", "crash", "unclear"
    code: int | None
    stderr: str


def _paths(doc, prefix=()):
    """Every (path) to a value in a JSON document, containers included."""
    out = [prefix]
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc[:6]):  # a few items of long lists are enough
            out += _paths(v, (*prefix, i))
    return out


def _get(doc, path):
    for k in path:
        doc = doc[k]
    return doc


def mutate_json(doc, rng: random.Random) -> tuple[str, str]:
    """One mutation of ``doc``: ``(how, text)``."""
    doc = copy.deepcopy(doc)
    paths = [p for p in _paths(doc) if p]
    op = rng.choice(["set", "set", "set", "delete", "add", "rename", "text", "truncate", "flip"])
    path = rng.choice(paths)
    parent, key = _get(doc, path[:-1]), path[-1]
    if op == "set":
        value = rng.choice(HOSTILE)
        parent[key] = value
        return f"set {'/'.join(map(str, path))} = {repr(value)[:30]}", json.dumps(doc)
    if op == "delete":
        del parent[key]
        return f"delete {'/'.join(map(str, path))}", json.dumps(doc)
    if op == "add":
        target = _get(doc, path) if isinstance(_get(doc, path), dict) else doc
        target["typo_key"] = 1
        return f"add typo_key under {'/'.join(map(str, path))}", json.dumps(doc)
    if op == "rename" and isinstance(parent, dict):
        parent[str(key) + "x"] = parent.pop(key)
        return f"rename {'/'.join(map(str, path))} -> {key}x", json.dumps(doc)
    text = json.dumps(doc)
    if op == "truncate":
        n = rng.randrange(1, len(text))
        return f"truncate at {n}", text[:n]
    if op == "flip":
        i = rng.randrange(len(text))
        return f"flip byte {i}", text[:i] + chr(rng.randrange(32, 127)) + text[i + 1 :]
    # "text" (and a rename of a list item): a value replaced by raw text
    parent[key] = "@@HOSTILE@@"
    token = rng.choice(HOSTILE_TEXT)
    return f"text {'/'.join(map(str, path))} = {token[:20]}", json.dumps(doc).replace('"@@HOSTILE@@"', token)


SITE_LINES = [
    'scene = "{scene}"',
    'source = "sim"',
    'sink = "null"',
    "frames = 1",
    "seed = 3",
    "hold_s = 0.5",
    "status_interval_s = 0",
    'log_level = "WARNING"',
    "[camera]",
    "width = 1280",
    "height = 720",
    "[http]",
    "max_clients = 4",
    "jpeg_quality = 85",
    "[window]",
    "vsync = true",
]
TOML_HOSTILE = [
    '"1920"',
    "-1",
    "1920.7",
    "nan",
    "inf",
    "1e400",
    "true",
    "[]",
    "{}",
    "9" * 5000,
    '"' + "x" * 100_000 + '"',
    "[" * 5000,
]


def mutate_site(rng: random.Random, scene: str) -> tuple[str, str]:
    lines = [x.format(scene=scene) for x in SITE_LINES]
    i = rng.randrange(len(lines))
    if lines[i] == "frames = 1" and rng.random() < 0.5:
        i = (i + 1) % len(lines)  # without a frame count the simulated rig runs 300 frames: slow, not wrong
    op = rng.choice(["value", "value", "value", "delete", "add", "truncate", "flip"])
    if op == "value" and "=" in lines[i]:
        k = lines[i].split("=")[0].strip()
        v = rng.choice(TOML_HOSTILE)
        lines[i] = f"{k} = {v}"
        how = f"{k} = {v[:20]}"
    elif op == "delete" and lines[i] != "frames = 1":
        how = f"delete {lines[i]}"
        del lines[i]
    elif op == "add":
        lines.insert(i, "typo_key = 1")
        how = f"typo_key at line {i}"
    else:
        text = "\n".join(lines)
        n = rng.randrange(1, len(text))
        if op not in ("truncate", "flip"):
            op = "flip"
        if op == "truncate":
            return f"truncate at {n}", text[:n]
        return f"flip byte {n}", text[:n] + chr(rng.randrange(32, 127)) + text[n + 1 :]
    return how, "\n".join(lines) + "\n"


IFC_HOSTILE = ["1.E400", "NAN", "$", "*", "#999999", "'unterminated", "()", ".NOTANENUM.", "-1", "''"]


def mutate_ifc(text: str, rng: random.Random) -> tuple[str, str]:
    lines = text.split("\n")
    data = [i for i, x in enumerate(lines) if x.startswith("#")]
    i = rng.choice(data)
    op = rng.choice(["misspell", "delete", "arg", "arg", "ref", "truncate", "flip", "schema", "duplicate"])
    if op == "misspell":
        head, _, rest = lines[i].partition("=")
        lines[i] = head + "=" + rest[:3] + "X" + rest[3:]
        return f"misspell line {i}", "\n".join(lines)
    if op == "delete":
        del lines[i]
        return f"delete line {i}", "\n".join(lines)
    if op in ("arg", "ref"):
        args = lines[i].split(",")
        j = rng.randrange(len(args))
        token = rng.choice(IFC_HOSTILE) if op == "arg" else "#" + str(rng.randrange(1, 400))
        args[j] = token if j else args[j].split("(")[0] + "(" + token
        lines[i] = ",".join(args)
        return f"{op} {j} of line {i} = {token}", "\n".join(lines)
    if op == "schema":
        return "schema IFC9", text.replace("IFC4", "IFC9", 1)
    if op == "duplicate":
        lines.insert(i, lines[i])
        return f"duplicate line {i}", "\n".join(lines)
    n = rng.randrange(1, len(text))
    if op == "truncate":
        return f"truncate at {n}", text[:n]
    return f"flip byte {n}", text[:n] + chr(rng.randrange(32, 127)) + text[n + 1 :]


def make_mutants(n: int, seed: int = 0) -> list[Mutant]:
    """``n`` mutants, a share of each kind: scene 35 %, site 25 %, overlay 20 %, IFC 20 %."""
    rng = random.Random(seed)
    scene = json.loads((SAMPLES / "pipes_scene.json").read_text())
    scene.pop("overlay_path", None)
    scene["overlay"] = {"primitives": []}
    scene["layout"] = scene.get("layout") or json.loads((SAMPLES / "demo_layout.json").read_text())
    overlay = json.loads((SAMPLES / "pipes_overlay.json").read_text())
    ifc = (SAMPLES / "demo_wall.ifc").read_text()
    kinds = ["scene"] * 7 + ["site"] * 5 + ["overlay"] * 4 + ["ifc"] * 4
    out = []
    for k in range(n):
        kind = kinds[k % len(kinds)]
        if kind == "scene":
            how, text = mutate_json(scene, rng)
        elif kind == "overlay":
            how, text = mutate_json(overlay, rng)
        elif kind == "site":
            how, text = mutate_site(rng, "@SCENE@")
        else:
            how, text = mutate_ifc(ifc, rng)
        out.append(Mutant(kind, how, text))
    return out


def _command(m: Mutant, folder: Path) -> list[str]:
    worker = [PY, str(ROOT / "run_projection.py")]
    quiet = ["--sink", "null", "--no-progress"]
    if m.kind == "scene":
        (folder / "scene.json").write_text(m.text)
        return [*worker, str(folder / "scene.json"), "--frames", "1", *quiet]
    if m.kind == "overlay":
        scene = json.loads((SAMPLES / "pipes_scene.json").read_text())
        scene["overlay_path"] = str(folder / "overlay.json")
        scene["layout_path"] = str(SAMPLES / "demo_layout.json") if "layout" not in scene else None
        if scene["layout_path"] is None:
            del scene["layout_path"]
        (folder / "overlay.json").write_text(m.text)
        (folder / "scene.json").write_text(json.dumps(scene))
        return [*worker, str(folder / "scene.json"), "--frames", "1", *quiet]
    if m.kind == "site":
        (folder / "site.toml").write_text(m.text.replace("@SCENE@", str(SAMPLES / "pipes_scene.json")))
        # without a frame count the simulated rig runs 300 frames: valid, only slow
        frames = [] if "frames =" in m.text else ["--frames", "2"]
        return [*worker, "--config", str(folder / "site.toml"), "--no-progress", *frames]
    (folder / "model.ifc").write_text(m.text)
    return [PY, "-m", "mpar_addon.bim.cli", "record", str(folder / "model.ifc"), "--start", "1", "0.35", "1.2",
            "--end", "1", "0.35", "2", "--diameter-mm", "20", "--confidence", "0.5"]  # fmt: skip


def run_mutant(m: Mutant) -> Outcome:
    with tempfile.TemporaryDirectory(prefix="mpar-fuzz-") as d:
        cmd = _command(m, Path(d))
        try:
            env = {**os.environ, "PYTHONPATH": str(ROOT)}
            r = subprocess.run(
                cmd, capture_output=True, text=True, timeout=TIMEOUT_S, cwd=d, errors="replace", env=env
            )
        except subprocess.TimeoutExpired:
            return Outcome(m, "hang", None, "")
    err = r.stderr
    lines = [x for x in err.splitlines() if x.strip()]
    if "Traceback" in err:
        verdict = "traceback"
    elif r.returncode < 0:
        verdict = "crash"
    elif r.returncode == 0:
        verdict = "accepted valid"
    elif r.returncode == 2 and len(lines) == 1 and "error: " in lines[0] and len(lines[0]) < 600:
        verdict = "clean error"
    else:
        verdict = "unclear"
    return Outcome(m, verdict, r.returncode, err[-2000:])


def run_all(mutants: list[Mutant], workers: int = 3) -> list[Outcome]:
    with ThreadPoolExecutor(workers) as pool:
        return list(pool.map(run_mutant, mutants))


def counts(outcomes: list[Outcome]) -> dict[str, int]:
    c = Counter(o.verdict for o in outcomes)
    return {
        k: c.get(k, 0) for k in ("clean error", "accepted valid", "traceback", "hang", "crash", "unclear")
    }


def report(outcomes: list[Outcome]) -> str:
    by_kind = Counter(o.mutant.kind for o in outcomes)
    c = counts(outcomes)
    head = (
        f"{len(outcomes)} mutants ({', '.join(f'{k} {v}' for k, v in sorted(by_kind.items()))}): "
        + ", ".join(f"{k} {v}" for k, v in c.items())
    )
    bad = [o for o in outcomes if o.verdict not in ("clean error", "accepted valid")]
    detail = [
        f"  {o.verdict}: {o.mutant.kind} {o.mutant.how} (exit {o.code}): {o.stderr.strip()[-300:]}"
        for o in bad[:10]
    ]
    return "\n".join([head, *detail])


if __name__ == "__main__":
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 200
    print(report(run_all(make_mutants(n))))
