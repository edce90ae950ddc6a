"""The syntax every command-line label list shares: `name[:key=value,...]` items separated by commas.

`--ttf off,libero:K=5,topk=100` and `--perturb noise:std=0.02,occlude:size=0.2,p=0.1` split the same way:
a bare `key=value` item continues the overrides of the label before it. What the names and keys mean
is up to the caller (`ttf_vla.settings`, `ttf_vla.envs.perturb`).
"""

from __future__ import annotations


def split_label_list(spec: str) -> list[str]:
    """`a,b:x=1,y=2,c` -> ["a", "b:x=1,y=2", "c"] (empty items dropped)."""
    labels: list[str] = []
    for item in (part.strip() for part in spec.split(",")):
        if not item:
            continue
        if "=" in item and ":" not in item and labels:
            labels[-1] += "," + item
        else:
            labels.append(item)
    return labels


def split_overrides(overrides: str, label: str) -> list[tuple[str, str]]:
    """`key=value,key=value` -> [(key, raw value)]."""
    items = []
    for item in overrides.split(","):
        if not item.strip():
            continue
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"bad override {item.strip()!r} in {label!r}; write key=value")
        items.append((key.strip(), raw.strip()))
    return items
