from __future__ import annotations

import json
from pathlib import Path

from mace_engine.atomic import atomic_file


def markdown_table(rows: list[dict], columns: list[str]) -> str:
    def fmt(v):
        if not isinstance(v, float):
            return str(v)
        return f"{v:.0f}" if abs(v) >= 1000 else f"{v:.3g}"  # 1002 s, not 1e+03
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(fmt(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def write_report(data: dict, columns: list[str], json_path: Path | None, md_path: Path | None, title: str,
                 sections: tuple[tuple[str, list[dict], list[str]], ...] = ()) -> str:
    """The Markdown (returned, and written to ``md_path``): ``title``, the table of ``data["rows"]``, then each of
    ``sections`` (heading, rows, columns) as a table of its own, then ``data["notes"]``; ``data`` as JSON to
    ``json_path``. Both files atomic."""
    md = f"# {title}\n\n" + markdown_table(data["rows"], columns)
    for heading, rows, cols in sections:
        if rows:
            md += f"\n## {heading}\n\n" + markdown_table(rows, cols)
    if data.get("notes"):
        md += "\n" + "\n".join(f"- {n}" for n in data["notes"]) + "\n"
    if json_path:
        with atomic_file(json_path, "w") as f:
            json.dump(data, f, indent=1)
    if md_path:
        with atomic_file(md_path, "w") as f:
            f.write(md)
    return md
