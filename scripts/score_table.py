"""Print a `dtpipe eval completion --json` file as a Markdown table (the model card's tables).

python scripts/score_table.py build/weights/score-cad.json
"""

from __future__ import annotations

import json
import sys


def table(doc: dict) -> str:
    who = [w for w in ("model", "network", "identity", "mirror") if w in doc["mean"]]
    head = "| class | n | " + " | ".join(f"{w} CD-l2 | {w} CD-l1 | {w} UCD-l2" for w in who) + " |"
    lines = [head, "|---|---:|" + "---:|" * (3 * len(who))]

    def cells(row: dict) -> str:
        return " | ".join(
            f"{row[w]['cd_l2']:.1f} | {row[w]['cd_l1']:.1f} | {row[w]['ucd_l2']:.1f}" for w in who
        )

    for r in doc["rows"]:
        lines.append(f"| {r['class']} | {r['n']} | {cells(r)} |")
    lines.append(f"| **mean** | {doc['pairs']} | {cells(doc['mean'])} |")
    gain = 1 - doc["mean"]["model"]["cd_l2"] / doc["mean"]["identity"]["cd_l2"]
    return "\n".join(lines) + f"\n\nCD-l2 {gain:.1%} below the identity baseline. {doc['convention']}.\n"


if __name__ == "__main__":
    for path in sys.argv[1:]:
        print(f"{path}\n\n{table(json.loads(open(path).read()))}")
