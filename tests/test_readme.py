"""The README's data-flow graph is the definitions' asset graph (its transitive reduction)."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_asset_graph_matches_the_definitions():
    from kneenav_pipeline.definitions import ALL_ASSETS

    deps = {k.to_user_string(): {d.to_user_string() for d in a.asset_deps[k]} for a in ALL_ASSETS for k in a.keys}

    def ancestors(node: str) -> set[str]:
        out = set()
        for d in deps[node]:
            out |= {d} | ancestors(d)
        return out

    # direct edges only: d -> n unless d is already upstream of another dependency of n
    expected = {(d, n) for n, ds in deps.items() for d in ds if not any(d in ancestors(o) for o in ds - {d})}
    block = README.read_text().split("```mermaid", 1)[1].split("```", 1)[0]
    drawn = set(re.findall(r"^\s*(\w+) --> (\w+)\s*$", block, flags=re.M))
    assert drawn == expected, f"missing {sorted(expected - drawn)}, extra {sorted(drawn - expected)}"
