"""The mounting drawing: the IMU on the horizontal shaft in the orientation a mounting asks for, as SVG.

Drawn in a cabinet projection of a right-handed bench frame: R along the shaft, pointing away from the motor
(the positive spin is right-handed about it), U up, T towards the viewer (R x U = T). The mounting's axis
(``+x`` ... ``-z``) goes along R; the two other IMU axes are completed right-handed (the next axis in x, y, z
order goes up), which is one of the four ways to fix the IMU with that axis along the shaft: the prompt's text
says which the fixture gives, the drawing shows the axis that matters.
"""

from __future__ import annotations

import html

import numpy as np

_SCREEN = {"R": np.array([1.0, 0.0]), "U": np.array([0.0, -1.0]), "T": np.array([-0.45, 0.32])}
_COLOURS = {"x": "#d62728", "y": "#1a9c3a", "z": "#1f5fd6"}


def axis_directions(axis: str | None) -> dict[str, tuple[str, int]]:
    """IMU axis letter -> (bench direction R/U/T, sign) for a mounting ``axis`` such as ``-y``.

    The axis goes along R; the next one (cyclic x -> y -> z) up, the third towards the viewer or away,
    whichever keeps the IMU frame right-handed."""
    if axis is None:
        return {}
    sign = -1 if axis[0] == "-" else 1
    a = "xyz".index(axis[1])
    b, c = "xyz"[(a + 1) % 3], "xyz"[(a + 2) % 3]
    # along-shaft = sign R, next = U, third = (sign R) x U = sign T
    return {axis[1]: ("R", sign), b: ("U", 1), c: ("T", sign)}


def mounting_svg(axis: str | None, title: str = "", width: int = 640, height: int = 400) -> str:
    """An SVG drawing of the IMU box on the shaft with its labelled axes, the shaft's positive direction and
    the spin sense; ``axis`` None: the box without axes (the prompt alone says how to fix it)."""
    ox, oy = 0.50 * width, 0.52 * height  # the box centre on the shaft
    s = 0.16 * width  # half the box's edge in screen units

    def pt(v):  # bench vector (R, U, T) -> screen point
        p = np.array([ox, oy]) + s * (v[0] * _SCREEN["R"] + v[1] * _SCREEN["U"] + v[2] * _SCREEN["T"])
        return f"{p[0]:.1f},{p[1]:.1f}"

    out = [f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {width} {height}" width="100%" '
           f'role="img" aria-label="{html.escape(title or "IMU on the shaft")}">',
           '<defs><marker id="ah" viewBox="0 0 10 10" refX="8" refY="5" markerWidth="5" markerHeight="5" '
           'orient="auto-start-reverse"><path d="M0,0 L10,5 L0,10 z" fill="context-stroke"/></marker></defs>',
           f'<rect width="{width}" height="{height}" fill="#ffffff"/>']
    # motor on the left, shaft through the box to the right
    out.append(f'<rect x="{0.01 * width:.0f}" y="{oy - 0.16 * height:.0f}" width="{0.11 * width:.0f}" '
               f'height="{0.32 * height:.0f}" rx="8" fill="#555" /><text x="{0.065 * width:.0f}" y="{oy + 6:.0f}" '
               f'font-size="{0.03 * width:.0f}" fill="#fff" text-anchor="middle" font-family="sans-serif">motor'
               '</text>')
    out.append(f'<rect x="{0.12 * width:.0f}" y="{oy - 0.025 * height:.0f}" width="{0.84 * width:.0f}" '
               f'height="{0.05 * height:.0f}" fill="#999" stroke="#444"/>')
    # the box: three visible faces (top, front, right side) of the cube [-1, 1]^3 in (R, U, T)
    faces = [((-1, 1, -1), (1, 1, -1), (1, 1, 1), (-1, 1, 1), "#e9e9e9"),   # top
             ((-1, -1, 1), (1, -1, 1), (1, 1, 1), (-1, 1, 1), "#d4d4d4"),   # front (towards the viewer)
             ((1, -1, -1), (1, 1, -1), (1, 1, 1), (1, -1, 1), "#bdbdbd")]   # right side
    for *corners, fill in faces:
        out.append(f'<polygon points="{" ".join(pt(np.array(c) * 0.8) for c in corners)}" fill="{fill}" '
                   'stroke="#222" stroke-width="2"/>')
    # positive shaft direction and the spin sense
    y_arrow = oy + 0.33 * height
    out.append(f'<line x1="{0.62 * width:.0f}" y1="{y_arrow:.0f}" x2="{0.97 * width:.0f}" y2="{y_arrow:.0f}" '
               'stroke="#444" stroke-width="3" marker-end="url(#ah)"/>'
               f'<text x="{0.60 * width:.0f}" y="{y_arrow + 6:.0f}" font-size="{0.03 * width:.0f}" '
               'font-family="sans-serif" fill="#222" text-anchor="end">shaft direction (spin +)</text>')
    ex = 0.93 * width
    out.append(f'<path d="M{ex - 14:.0f},{oy - 0.09 * height:.0f} A 16 40 0 1 0 {ex + 14:.0f},'
               f'{oy - 0.09 * height:.0f}" fill="none" stroke="#444" stroke-width="3" marker-end="url(#ah)"/>')
    for letter, (direction, sign) in axis_directions(axis).items():
        v = np.zeros(3)
        v["RUT".index(direction)] = sign
        along = direction == "R"
        tip = v * (2.05 if along else 1.45)
        colour = _COLOURS[letter]
        dash = ' stroke-dasharray="8,6"' if direction == "T" and sign < 0 else ""  # into the page
        out.append(f'<line x1="{pt(np.zeros(3)).split(",")[0]}" y1="{pt(np.zeros(3)).split(",")[1]}" '
                   f'x2="{pt(tip).split(",")[0]}" y2="{pt(tip).split(",")[1]}" stroke="{colour}" '
                   f'stroke-width="{9 if along else 6}"{dash} marker-end="url(#ah)"/>')
        lx, ly = (float(c) for c in pt(tip * (1.0 if along else 1.22)).split(","))
        if along:  # above the arrow's tip, clear of the shaft, the motor and the spin arrow
            ly -= 0.10 * height
        out.append(f'<text x="{lx:.0f}" y="{ly + 12:.0f}" font-size="{0.06 * width:.0f}" font-weight="bold" '
                   f'font-family="sans-serif" fill="{colour}" text-anchor="middle">+{letter}</text>')
    if axis is None:
        out.append(f'<text x="{ox:.0f}" y="{0.12 * height:.0f}" font-size="{0.04 * width:.0f}" '
                   'font-family="sans-serif" text-anchor="middle">orientation: as the prompt says</text>')
    else:
        out.append(f'<text x="{0.02 * width:.0f}" y="{0.985 * height:.0f}" font-size="{0.045 * width:.0f}" '
                   f'font-weight="bold" font-family="sans-serif" fill="{_COLOURS[axis[1]]}">'
                   f'{html.escape(axis)} along the shaft</text>')
    out.append("</svg>")
    return "".join(out)
