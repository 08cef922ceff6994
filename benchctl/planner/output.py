"""A plan written as an ordinary procedure file (``benchctl-procedure/1``) that ``check`` and ``run`` take.

The file carries the spec's noise, targets, model and remount time in its ``planned:`` section, so ``benchctl
check`` predicts its accuracy with the noise it was planned for; the text is read back by the procedure loader
before anything uses it (what is written is what was checked).
"""

from __future__ import annotations

import json

import numpy as np
import yaml

from benchctl.planner.information import Motion, Shape, build_procedure
from benchctl.planner.spec import DENSITY_UNIT, ENTRIES, QUANTITIES, TRIADS, Bench, PlanSpec
from benchctl.procedure import FORMAT, ProcedureError, parse_procedure
from benchctl.yamlpos import YamlDocument

_TARGET_UNIT = {"scale": "", "misalignment": " rad", "bias": {"accelerometer": " m/s^2", "gyroscope": " rad/s"}}


def _q(text: str) -> str:
    return json.dumps(text, ensure_ascii=False)  # a JSON string is a YAML scalar


def _num(x: float) -> str:
    return repr(float(x))


def _target_text(spec: PlanSpec) -> list[str]:
    lines = []
    for triad in TRIADS:
        parts = []
        for quantity in QUANTITIES:
            mine = [tg for tg in spec.targets if tg.triad == triad and tg.quantity == quantity]
            if not mine:
                continue
            unit = _TARGET_UNIT[quantity]
            unit = unit[triad] if isinstance(unit, dict) else unit
            if mine[0].entry is None:
                parts.append(f"{quantity}: {_q(_num(mine[0].value) + unit)}")
            else:  # per entry: a list, a missing entry not bounded (written as a huge value would lie)
                values = {tg.entry: tg.value for tg in mine}
                if len(values) != len(ENTRIES[quantity]):
                    continue
                parts.append(f"{quantity}: [" + ", ".join(_q(_num(values[i]) + unit)
                                                           for i in range(len(values))) + "]")
        if parts:
            lines.append(f"    {triad}: {{{', '.join(parts)}}}")
    return lines


def procedure_text(spec: PlanSpec, bench: Bench, shape: Shape, durations, motion: Motion, header: str = "") -> str:
    """The YAML text of the planned procedure."""
    durations = np.asarray(durations, float)
    site = {k: v for k, v in spec.site.items() if v is not None}
    lines = [f"# {line}" for line in header.splitlines()] + [
        f"format: {FORMAT}",
        f"name: {_q(spec.name)}",
        f"description: {_q(spec.description or 'planned by benchctl plan: the shortest procedure whose bound meets the spec')}",
        f"sample_rate: {_num(motion.sample_rate_hz)} Hz",
        "site: {" + ", ".join(f"{k}: {json.dumps(v)}" for k, v in site.items()) + "}",
        f"defaults: {{accel: {_num(motion.accel_rad_s2)} rad/s^2, settle: {_num(motion.settle_s)} s}}",
        "mountings:",
    ]
    proc = build_procedure(shape, durations, motion, site)
    for m in proc.mountings:
        lines += [f"  - name: {_q(m.name)}", f"    axis: {_q(m.axis)}", f"    prompt: {_q(m.prompt)}", "    steps:"]
        for step in m.steps:
            if step.kind == "stop":
                lines.append(f"      - stop: {{duration: {step.duration_s:.2f} s}}")
            else:
                lines.append(f"      - spin: {{rate: {_num(step.rate_rad_s)} rad/s, duration: {step.duration_s:.2f} s}}")
    lines.append(f"solve: {{methods: [{', '.join(spec.methods)}], gauge: {spec.gauge}}}")
    if spec.limits_raw is not None:
        lines += yaml.safe_dump({"limits": spec.limits_raw}, sort_keys=False, default_flow_style=None,
                                allow_unicode=True).rstrip().splitlines()
    noise = spec.noise
    lines += [
        "planned:",
        "  noise: {" + ", ".join(
            f"{triad}: [" + ", ".join(_q(f"{x:.6g} {DENSITY_UNIT[triad]}") for x in getattr(noise, triad)) + "]"
            for triad in TRIADS) + "}",
        "  targets:",
        *_target_text(spec),
        f"  model: {{lever_arm: {json.dumps(spec.model.lever_arm)}, g_sensitivity: "
        f"{json.dumps(spec.model.g_sensitivity)}, earth_rate: {json.dumps(spec.model.earth_rate)}}}",
        f"  remount: {_num(bench.remount_s)} s",
    ]
    if spec.path is not None:
        lines.append(f"  spec: {{file: {_q(str(spec.path))}, sha256: {_q(spec.sha256)}}}")
    return "\n".join(lines) + "\n"


def read_back(text: str, name: str = "<planned procedure>"):
    """The procedure of a planned text, through the ordinary loader (raises if the planner wrote a bad file)."""
    try:
        return parse_procedure(YamlDocument(text, name, ProcedureError))
    except ProcedureError as exc:
        raise RuntimeError(f"the planner wrote a procedure its own loader refuses: {exc}") from None


def writer(spec: PlanSpec, bench: Bench, header: str = ""):
    """(shape, durations, motion) -> (procedure read back, text), for :func:`benchctl.planner.search.plan`."""

    def write(shape, durations, motion):
        text = procedure_text(spec, bench, shape, durations, motion, header)
        return read_back(text), text

    return write
