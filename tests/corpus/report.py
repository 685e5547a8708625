"""The corpus test's failing cases grouped by the engineer of issue 21 who owns the fix.

``ROBOMILL_CORPUS_RECORD=rec.jsonl pytest tests/test_corpus.py`` records one line per case;
``python -m tests.corpus.report rec.jsonl OUT.md`` writes the Markdown list (and, with
``--known``, the ``KNOWN_FAILING`` dict for tests/test_corpus.py on stdout).
"""

from __future__ import annotations

import datetime
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
FIT_POINTS = (
    "wrong-part",
    "x1000",
    "over-25.4",
    "probe-radius-wrong",
    "export-m-tag-radius",
    "export-units-in",
    "x-huge",
)

OWNERS = {
    "OUT": "output safety (cam/outdir.py, cam/atomic.py, out_dir of every command, part names)",
    "VAL": "options and files' numeric fields (compensation/cli/options.py, world, cell, robot, "
    "CL, part fields, cam/limits.py, web/cli.py)",
    "FIT": "measurement vs part, models and plugins (metrology/align/, compensation/model.py)",
    "RUN": "batch (compensation/batch.py, compensate)",
    "SCALE": "large inputs",
    "CORPUS": "the points readers (metrology/points.py, metrology/importers.py: nobody's files) "
    "or the corpus's own expectation",
    "UNOWNED": "no brief names the lines (the lead decides): cam/part.py's field checks "
    "(SCALE holds the file for speed, OUT its name field), measure-report's load_points call",
}


def owner(cid: str, problems: list[str]) -> str:
    text = " ".join(problems)
    if "wrote outside" in text or "inputs changed" in text or "wrote /tmp" in text:
        return "OUT"
    if cid.startswith("out-") or cid.startswith("part-name"):
        return "OUT"
    if cid.startswith("part-") and cid.endswith("-info"):
        return "UNOWNED"
    if cid == "points-feature-unknown-report":
        return "UNOWNED"
    if cid.startswith("points-batch"):
        return "RUN"
    if cid.startswith("model-"):
        return "FIT"
    if cid.startswith("points-"):
        return "FIT" if any(k in cid for k in FIT_POINTS) else "CORPUS"
    return "VAL"  # options, part/cell/robot/world/CL fields


def main(argv: list[str]) -> None:
    record, out = Path(argv[0]), Path(argv[1])
    cases = {c["id"]: c for c in json.loads((HERE / "cases.json").read_text())}
    results = {}
    for line in record.read_text().splitlines():
        r = json.loads(line)
        results[r["id"]] = r["problems"]
    failing = {cid: p for cid, p in results.items() if p}
    groups: dict[str, list[str]] = {k: [] for k in OWNERS}
    for cid, p in failing.items():
        groups[owner(cid, p)].append(cid)
    now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    lines = [
        f"# Corpus failures ({now})",
        "",
        f"{len(results)} of {len(cases)} cases run ({sum(c['slow'] for c in cases.values())} "
        f"marked slow), {len(failing)} failing. Rerun one: `OMP_NUM_THREADS=1 .venv/bin/python "
        "-m pytest -p no:xdist -q tests/test_corpus.py -k ID` (slow cases: add `-m slow`).",
        "Cases are in tests/corpus/cases.json (argv with placeholders, files under "
        "tests/corpus/files/).",
        "",
    ]
    for who, ids in groups.items():
        if not ids:
            continue
        lines += [f"## {who}: {OWNERS[who]} ({len(ids)})", ""]
        for cid in sorted(ids):
            c = cases[cid]
            msg = "; ".join(failing[cid])[:260].replace("\n", " ")
            lines.append(f"- `{cid}` ({c['expect']}; `{' '.join(c['argv'][:2])}`): {msg}")
        lines.append("")
    out.write_text("\n".join(lines))
    if "--known" in argv:
        print("KNOWN_FAILING: dict[str, str] = {")
        for who, ids in groups.items():
            for cid in sorted(ids):
                print(f'    "{cid}": "{who}",')
        print("}")


if __name__ == "__main__":
    main(sys.argv[1:])
