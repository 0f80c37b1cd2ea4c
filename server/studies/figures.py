"""``flexrig figures``: every figure the documents state, computed, pinned in docs/figures.json
and rendered into the documents (README.md and docs/*.md).

Three parts, kept apart:

* computation -- :mod:`server.studies.figure_groups` (one function per group, pure);
* this module -- the file (:func:`load`, :func:`merge`, :func:`write`), its stamp
  (:func:`stamp_hash` of the numerical sources), the comparison of a recomputation with the
  file (:func:`compare`, :func:`compare_figures`, both under
  :func:`server.studies.figure_groups.within`) and the command (:func:`run`, :func:`print_summary`);
* rendering -- :mod:`server.studies.figure_render` (the documents' sections between markers).

``docs/figures.json``: ``stamp`` (``source_hash`` and what it covers, when, on what), ``groups``
(per group: the source hash it was computed with, when, wall time, figure count) and
``figures`` (per figure ``group.case.key``: ``value``, ``unit``, ``tolerance``, ``command``,
``seed``). ``--only`` replaces the named groups and keeps the others.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from server.studies.figure_groups import (  # noqa: F401  (re-exported for the tests and callers)
    EXACT,
    GROUPS,
    GroupResult,
    Recorder,
    compute,
    parse_groups,
    tolerance_text,
    within,
)
from server.studies.figure_render import documents, render_documents

ROOT = Path(__file__).resolve().parents[2]
FIGURES_PATH = ROOT / "docs" / "figures.json"
README_PATH = ROOT / "README.md"
# the numerical sources the stamp covers besides every .py file of estimator_core and
# rig_emulator and their subpackages (the numba cache key): the estimator figures are computed
# in server/studies/evaluation.py, the runs and the tolerances are defined in
# server/studies/figure_groups.py, the timings in server/studies/bench.py, the trajectory set
# of the geometric nonlinearity in server/studies/nonlinearity.py, the fault studies in
# server/studies/faults.py (rendering,
# server/studies/figure_render.py, changes no number and is left out)
STAMP_EXTRA = ("server/studies/evaluation.py", "server/studies/figure_groups.py",
               "server/studies/bench.py", "server/studies/nonlinearity.py",
               "server/studies/faults.py")


def document_paths() -> list[Path]:
    """Every document with figures markers: README.md and docs/*.md (listed when rendering)."""
    return documents(ROOT)

# ----------------------------------------------------------------------------- the stamp


def stamp_hash() -> str:
    """Hash of the numerical sources: the .py files of estimator_core and rig_emulator with
    their subpackages (the numba cache key, ``estimator_core._jit.source_hash``) plus
    :data:`STAMP_EXTRA`."""
    from estimator_core._jit import source_hash

    return source_hash(STAMP_EXTRA)


# ----------------------------------------------------------------------------- file


def load(path: Path = FIGURES_PATH) -> dict:
    with open(path, encoding="utf-8") as fh:
        return json.load(fh)


def merge(old: dict | None, results: list[GroupResult], stamp: str) -> dict:
    """A new figures document: ``old`` with the groups of ``results`` replaced."""
    now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    groups = dict(old["groups"]) if old else {}
    figures = dict(old["figures"]) if old else {}
    for r in results:
        if r.status != "done":
            continue
        figures = {k: v for k, v in figures.items() if not k.startswith(r.name + ".")}
        figures.update(r.figures)
        groups[r.name] = {"source_hash": stamp, "generated": now, "wall_s": round(r.wall_s, 1),
                          "figures": len(r.figures),
                          "command": f"flexrig figures --only {r.name}"}
    order = {g: i for i, g in enumerate(GROUPS)}
    groups = dict(sorted(groups.items(), key=lambda kv: order.get(kv[0], 99)))
    figures = dict(sorted(figures.items(),
                          key=lambda kv: order.get(kv[0].split(".", 1)[0], 99)))
    return {
        "stamp": {"source_hash": stamp,
                  "sources": ["estimator_core/**/*.py", "rig_emulator/**/*.py", *STAMP_EXTRA],
                  "generated": now, "python": platform.python_version(),
                  "numpy": np.__version__, "machine": f"{platform.machine()}, "
                                                      f"{os.cpu_count()} cores"},
        "groups": groups,
        "figures": figures,
    }


def dumps(doc: dict) -> str:
    """The document as JSON with one line per figure (readable diffs)."""
    head = {k: v for k, v in doc.items() if k != "figures"}
    text = json.dumps(head, indent=1, ensure_ascii=False)[:-2]  # without the closing "\n}"
    lines = [f" {json.dumps(name, ensure_ascii=False)}: {json.dumps(fig, ensure_ascii=False)}"
             for name, fig in doc["figures"].items()]
    return text + ',\n "figures": {\n' + ",\n".join(lines) + "\n }\n}\n"


def write(doc: dict, path: Path = FIGURES_PATH) -> None:
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(dumps(doc), encoding="utf-8")
    tmp.replace(path)


# ----------------------------------------------------------------------------- comparison


@dataclass(frozen=True)
class Moved:
    figure: str
    pinned: Any
    value: Any
    tolerance: dict
    reason: str  # 'moved' | 'new' | 'missing'


def compare_figures(pinned: dict, figures: dict[str, dict]) -> tuple[list[Moved], list[Moved]]:
    """Recomputed ``figures`` against the pinned ones (``pinned["figures"]``), each under its
    pinned tolerance: (failures -- moved beyond the tolerance or not pinned --, timings)."""
    failed, timings = [], []
    figs = pinned["figures"]
    for name, new in figures.items():
        old = figs.get(name)
        if old is None:
            failed.append(Moved(name, None, new["value"], new["tolerance"], "new"))
            continue
        tol = old["tolerance"]
        if tol["kind"] == "timing":
            timings.append(Moved(name, old["value"], new["value"], tol, "timing"))
        elif not within(tol, old["value"], new["value"]):
            failed.append(Moved(name, old["value"], new["value"], tol, "moved"))
    return failed, timings


def compare(pinned: dict, results: list[GroupResult]) -> tuple[list[Moved], list[Moved]]:
    """Recomputed groups against the pinned document: (failures, timings); a figure pinned
    but no longer computed fails too."""
    failed, timings = [], []
    figs = pinned["figures"]
    for r in results:
        if r.status != "done":
            continue
        if r.name not in pinned["groups"]:
            failed.append(Moved(f"{r.name}.*", None, None, EXACT, "group not in the file"))
            continue
        f, t = compare_figures(pinned, r.figures)
        failed += f
        timings += t
        for name in figs:
            if name.startswith(r.name + ".") and name not in r.figures:
                failed.append(Moved(name, figs[name]["value"], None, figs[name]["tolerance"],
                                    "missing"))
    return failed, timings


# ----------------------------------------------------------------------------- command


def _table(rows: list[list[str]], head: list[str]) -> str:
    widths = [max(len(str(x)) for x in col) for col in zip(head, *rows, strict=True)]
    lines = ["  ".join(str(h).ljust(w) for h, w in zip(head, widths, strict=True))]
    lines += ["  ".join(str(c).ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    return "\n".join(lines)


def _fmt(x: Any) -> str:
    if x is None or isinstance(x, (bool, str)):
        return str(x)
    return f"{x:.6g}"


def moved_table(moved: list[Moved]) -> str:
    rows = []
    for m in moved:
        change = ""
        if isinstance(m.pinned, (int, float)) and isinstance(m.value, (int, float)) \
                and not isinstance(m.pinned, bool) and m.pinned:
            change = f"{100 * (m.value / m.pinned - 1):+.1f} %"
        rows.append([m.figure, _fmt(m.pinned), _fmt(m.value), change,
                     tolerance_text(m.tolerance), m.reason])
    return _table(rows, ["figure", "pinned", "now", "change", "tolerance", ""])


def run(names: tuple[str, ...] | None, check: bool, progress: Callable[[str], None] | None,
        path: Path = FIGURES_PATH, docs: list[Path] | None = None,
        render_only: bool = False) -> tuple[int, dict]:
    """``flexrig figures``: (exit code, JSON summary). Without ``check``: compute, merge into
    ``path``, stamp, render the documents ``docs`` (default :func:`document_paths`: README.md
    and docs/*.md). With ``check``: compute and compare, write nothing. ``render_only``: render
    the documents from ``path`` as it is."""
    names = tuple(GROUPS) if names is None else names
    stamp = stamp_hash()
    pinned = load(path) if path.exists() else None
    if (check or render_only) and pinned is None:
        return 2, {"error": f"{path} does not exist: run `flexrig figures` first"}
    if render_only:
        rendered, skipped = render_documents(pinned, document_paths() if docs is None else docs)
        return 0, {"file": str(path), "source_hash": stamp, "check": False, "groups": {},
                   "pinned_source_hash": pinned["stamp"]["source_hash"], "rendered": rendered,
                   "skipped": skipped, "groups_from_other_sources": []}
    results = compute(names, progress)
    summary: dict[str, Any] = {
        "file": str(path), "source_hash": stamp, "check": check,
        "groups": {r.name: {"status": r.status, "wall_s": round(r.wall_s, 1),
                            "figures": len(r.figures), **({"message": r.message}
                                                          if r.message else {})}
                   for r in results}}
    if check:
        failed, timings = compare(pinned, results)
        summary.update({
            "pinned_source_hash": pinned["stamp"]["source_hash"],
            "ok": not failed,
            "moved": [m.__dict__ for m in failed],
            "timings": [{"figure": t.figure, "pinned": t.pinned, "now": t.value}
                        for t in timings]})
        summary["text"] = moved_table(failed) if failed else ""
        summary["timings_text"] = _table(
            [[t.figure, _fmt(t.pinned), _fmt(t.value)] for t in timings],
            ["timing (reported, not pinned)", "pinned", "now"]) if timings else ""
        return (1 if failed else 0), summary
    # merged into the file as it is now, not as it was before the (long) computation: two
    # `--only` runs of different groups side by side keep each other's groups
    doc = merge(load(path) if path.exists() else None, results, stamp)
    write(doc, path)
    stale = [g for g, meta in doc["groups"].items()
             if meta["source_hash"] != stamp and g not in names]
    rendered, skipped = render_documents(doc, document_paths() if docs is None else docs)
    summary.update({"written": True, "rendered": rendered, "skipped": skipped,
                    "groups_from_other_sources": stale})
    return 0, summary


def print_summary(code: int, s: dict, out=sys.stdout) -> None:
    if "error" in s:
        print(s["error"], file=out)
        return
    rows = [[name, g["status"], f"{g['wall_s']:.1f}", str(g["figures"]), g.get("message", "")]
            for name, g in s["groups"].items()]
    if rows:
        print(_table(rows, ["group", "status", "wall [s]", "figures", ""]), file=out)
    if s.get("pinned_source_hash") not in (None, s["source_hash"]):
        print(f"stamp of {s['file']}: {s['pinned_source_hash']}; the numerical sources now hash "
              f"to {s['source_hash']} (stale)", file=out)
    if s["check"]:
        if s["timings_text"]:
            print("\n" + s["timings_text"], file=out)
        if code:
            print(f"\n{len(s['moved'])} figure(s) moved beyond their tolerance (pinned with "
                  f"sources {s['pinned_source_hash']}, now {s['source_hash']}):", file=out)
            print(s["text"], file=out)
        else:
            print("\nall figures within their tolerances", file=out)
        return
    if s["groups"]:
        print(f"\nwrote {s['file']} (stamp {s['source_hash']})", file=out)
    print(f"rendered in README.md and docs/*.md: {', '.join(s['rendered']) or 'nothing'}",
          file=out)
    for name, why in s["skipped"].items():
        print(f"  not rendered: {name} ({why})", file=out)
    if s["groups_from_other_sources"]:
        print("  groups computed with other sources (confirm with `flexrig figures --check "
              f"--only {','.join(s['groups_from_other_sources'])}`): "
              f"{', '.join(s['groups_from_other_sources'])}", file=out)
