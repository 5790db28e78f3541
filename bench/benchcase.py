"""What the model benchmarks share: a seeded model and input for a case, and readings
of this process's memory and the machine's load."""

from __future__ import annotations

import re
from pathlib import Path

import torch

from umvs.models import CasMVSNetConfig, MVSNetConfig, build_model

#: Hypotheses handed to CasMVSNet: the DTU cam files' 192 planes set its base interval.
CAS_INPUT_PLANES = 192


def build_case(case: dict, device) -> tuple[torch.nn.Module, list[torch.Tensor]]:
    """Model (eval mode) and ``[images, K, world_to_cam, depth_values]`` for a case
    ``{backbone, views, height, width, depths}``; the same seeds give the same input."""
    torch.manual_seed(0)
    if case["backbone"] == "mvsnet":
        model = build_model("mvsnet", MVSNetConfig(num_depths=case["depths"], validate_inputs=False))
        planes = case["depths"]
    else:
        model = build_model("casmvsnet", CasMVSNetConfig(validate_inputs=False))
        planes = CAS_INPUT_PLANES
    views, height, width = case["views"], case["height"], case["width"]
    generator = torch.Generator().manual_seed(1)
    images = torch.rand(1, views, 3, height, width, generator=generator)
    K = torch.tensor([[1.2 * width, 0, width / 2], [0, 1.2 * width, height / 2], [0, 0, 1]]).expand(1, views, 3, 3).clone()
    world_to_cam = torch.eye(4).expand(1, views, 4, 4).clone()
    for view in range(1, views):
        world_to_cam[:, view, 0, 3] = 40.0 * (-1) ** view * ((view + 1) // 2)
    depth_values = torch.linspace(425.0, 425.0 + 2.5 * planes, planes)[None]
    return model.to(device).eval(), [t.to(device) for t in (images, K, world_to_cam, depth_values)]


def proc_status_kb(key: str) -> int:
    """A ``/proc/self/status`` field in kB (e.g. ``VmHWM``, the peak resident set)."""
    return int(re.search(rf"^{key}:\s+(\d+) kB", Path("/proc/self/status").read_text(), re.M).group(1))


def loadavg() -> float | None:
    try:
        return float(Path("/proc/loadavg").read_text().split()[0])
    except OSError:
        return None


def matched_lines(rows: list[dict], reference: str, cell) -> list[str]:
    """:func:`umvs.eval.tradeoff.match`'s rows as lines: each of ``reference``'s clouds,
    the other model's most complete one at no worse accuracy (its drop) and the verdict,
    then how many were matched; ``cell(entry)`` writes one cloud's scores (``None``:
    the other model has no cloud that accurate)."""
    lines = []
    for row in rows:
        found = row["candidate"]
        at = "" if found is None else f" (drop {found['drop']:g})"
        verdict = "as complete" if row["as_complete"] else "less complete"
        lines.append(f"  {reference} drop {row['reference']['drop']!s:5s} {cell(row['reference'])}  ->  {cell(found)}{at}: {verdict}")
    count = sum(row["as_complete"] for row in rows)
    lines.append(f"  as complete at no worse accuracy against {count} of {len(rows)} of {reference}'s clouds")
    return lines
