"""SVG and PNG drawing without a plotting dependency: line charts with bands (the learning curves
of `bench.py table` and the run report), heatmaps (attention and bias maps) and PNG files written
with zlib (rendered frames).
"""
import base64
import math
import struct
import zlib
from xml.sax.saxutils import escape as xml_escape

import numpy as np



# ---------------------------------------------------------------------------------------------
# SVG line charts, written as text (no plotting dependency): learning curves of `bench.py table`

CHART_MARGIN = {"left": 64, "right": 20, "top": 34, "bottom": 50}   # px around the plot area (legend aside)
CHART_TICKS = 5                    # about this many ticks per axis
CHART_FONT = 12                    # px, tick labels and legend; the title is 2 px larger
CHART_LEGEND_ROW = 18              # px per legend row, under the x label
CHART_BAND_OPACITY = 0.18          # fill opacity of a series' band
FLOOR_COLOR = "#777777"            # the dashed replay floor of a chart
CHART_PALETTE = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf")


def nice_ticks(low, high, count=CHART_TICKS):
    """About `count` round tick values (1, 2 or 5 times a power of ten apart) from at or below
    `low` to at or above `high`; an empty range is widened by one unit each side."""
    if not high > low:
        low, high = low - 1.0, high + 1.0
    raw = (high - low) / count
    power = 10.0 ** math.floor(math.log10(raw))
    step = next(m * power for m in (1, 2, 5, 10) if m * power >= raw)
    first, last = math.floor(low / step + 1e-9), math.ceil(high / step - 1e-9)
    return [round(k * step, 12) for k in range(first, last + 1)]


def tick_label(value):
    """A tick value as short text: 0.25, 40, 12k, 1.5k."""
    return f"{value / 1000:g}k" if abs(value) >= 1000 else f"{value:g}"


def _finite_rows(*columns):
    """Rows of floats of equal-length columns, a row with any non-finite entry left out."""
    rows = [tuple(float(v) for v in row) for row in zip(*columns)]
    return [row for row in rows if all(math.isfinite(v) for v in row)]


def _legend_layout(labels, left, right):
    """(x, row) of each legend entry: left to right, wrapped to a new row at `right`."""
    x, row, places = left, 0, []
    for label in labels:
        entry = (3 + 0.6 * len(label)) * CHART_FONT       # swatch, gap, text at ~0.6 em per character
        if x + entry > right and x > left:
            x, row = left, row + 1
        places.append((x, row))
        x += entry
    return places


def svg_line_chart(title, x_label, y_label, series, width=480, height=320, x_range=(), y_range=()):
    """One line chart as an SVG document (text). `series`: a list of dicts with `label`, `x` and
    `y` (equal-length lists), optional `band_low` / `band_high` (a shaded band on the same x, e.g.
    the min and max over seeds), `color` (default: the palette by position) and `dashed` (e.g. a
    floor). Non-finite points are left out. `x_range` / `y_range`: values the axes show at least
    (e.g. (0, 1) for a rate; data outside them widen the axes). Each series is one <polyline>, its
    band one <polygon>; axes get round ticks, and the legend sits under the x label (the plot area
    shrinks to make room)."""
    colors = [s.get("color") or CHART_PALETTE[i % len(CHART_PALETTE)] for i, s in enumerate(series)]
    lines = [_finite_rows(s["x"], s["y"]) for s in series]
    bands = [_finite_rows(s["x"], s["band_low"], s["band_high"]) if "band_low" in s else [] for s in series]
    xs = [row[0] for rows in lines + bands for row in rows]
    ys = [v for rows in lines + bands for row in rows for v in row[1:]]
    x_ticks = nice_ticks(min(xs + list(x_range), default=0.0), max(xs + list(x_range), default=1.0))
    y_ticks = nice_ticks(min(ys + list(y_range), default=0.0), max(ys + list(y_range), default=1.0))
    left, right, top = CHART_MARGIN["left"], width - CHART_MARGIN["right"], CHART_MARGIN["top"]
    legend = _legend_layout([s["label"] for s in series], left, right)
    legend_rows = 1 + max((row for _, row in legend), default=-1)
    bottom = height - CHART_MARGIN["bottom"] - legend_rows * CHART_LEGEND_ROW

    def px_x(x):
        return left + (x - x_ticks[0]) / (x_ticks[-1] - x_ticks[0]) * (right - left)

    def px_y(y):
        return bottom - (y - y_ticks[0]) / (y_ticks[-1] - y_ticks[0]) * (bottom - top)

    def points(rows):
        return " ".join(f"{px_x(x):.1f},{px_y(y):.1f}" for x, y in rows)

    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
           f'viewBox="0 0 {width} {height}" font-family="sans-serif" font-size="{CHART_FONT}">',
           f'<rect width="{width}" height="{height}" fill="white"/>',
           f'<text x="{width / 2:.1f}" y="{top - CHART_FONT}" text-anchor="middle" font-size="{CHART_FONT + 2}">'
           f'{xml_escape(title)}</text>']
    for t in x_ticks:
        out.append(f'<line x1="{px_x(t):.1f}" y1="{top}" x2="{px_x(t):.1f}" y2="{bottom}" stroke="#e5e5e5"/>')
        out.append(f'<text x="{px_x(t):.1f}" y="{bottom + CHART_FONT + 4}" text-anchor="middle">{tick_label(t)}</text>')
    for t in y_ticks:
        out.append(f'<line x1="{left}" y1="{px_y(t):.1f}" x2="{right}" y2="{px_y(t):.1f}" stroke="#e5e5e5"/>')
        out.append(f'<text x="{left - 6}" y="{px_y(t):.1f}" text-anchor="end" dominant-baseline="middle">'
                   f'{tick_label(t)}</text>')
    out.append(f'<rect x="{left}" y="{top}" width="{right - left}" height="{bottom - top}" fill="none" stroke="#444"/>')
    out.append(f'<text x="{(left + right) / 2:.1f}" y="{bottom + 2 * CHART_FONT + 10}" text-anchor="middle">'
               f'{xml_escape(x_label)}</text>')
    out.append(f'<text transform="translate({CHART_FONT + 2},{(top + bottom) / 2:.1f}) rotate(-90)" '
               f'text-anchor="middle">{xml_escape(y_label)}</text>')
    if not xs:
        out.append(f'<text x="{(left + right) / 2:.1f}" y="{(top + bottom) / 2:.1f}" text-anchor="middle" '
                   f'fill="#888">no data</text>')
    for band, color in zip(bands, colors):
        if band:
            outline = points([(x, hi) for x, _, hi in band]) + " " + points([(x, lo) for x, lo, _ in reversed(band)])
            out.append(f'<polygon points="{outline}" fill="{color}" fill-opacity="{CHART_BAND_OPACITY}" stroke="none"/>')
    for s, line, color in zip(series, lines, colors):
        dash = ' stroke-dasharray="6,4"' if s.get("dashed") else ""
        out.append(f'<polyline points="{points(line)}" fill="none" stroke="{color}" stroke-width="2"{dash}/>')
        if len(line) == 1:  # a lone point draws no line
            out.append(f'<circle cx="{px_x(line[0][0]):.1f}" cy="{px_y(line[0][1]):.1f}" r="3" fill="{color}"/>')
    for s, color, (x, row) in zip(series, colors, legend):
        y = bottom + CHART_MARGIN["bottom"] + (row + 0.5) * CHART_LEGEND_ROW        # rows under the x label
        out.append(f'<line x1="{x:.1f}" y1="{y}" x2="{x + 1.5 * CHART_FONT:.1f}" y2="{y}" stroke="{color}" '
                   f'stroke-width="3"/>')
        out.append(f'<text x="{x + 2 * CHART_FONT:.1f}" y="{y}" dominant-baseline="middle">{xml_escape(s["label"])}</text>')
    out.append("</svg>")
    return "\n".join(out)


def svg_panels(charts, width, height):
    """SVG documents of one size (e.g. from svg_line_chart) side by side in one SVG document."""
    inner = "\n".join(f'<g transform="translate({i * width},0)">\n{chart}\n</g>' for i, chart in enumerate(charts))
    return (f'<svg xmlns="http://www.w3.org/2000/svg" width="{width * len(charts)}" height="{height}" '
            f'viewBox="0 0 {width * len(charts)} {height}">\n{inner}\n</svg>\n')
MAP_CELL, MAP_SMALL_CELL = 6, 3      # px per token pair: labelled attention maps, small bias maps
MAP_FONT = 5.5                       # px, token names beside a labelled map
MAP_LABEL_SPACE = 46                 # px for the token names left of and above a labelled map
MAP_TITLE_SPACE = 14                 # px above a map for its title
MAP_BAR_SPACE = 20                   # px under a map for its colour bar and range
COLOUR_BAR_STEPS = 64                # colours in a colour bar
# colour stops, low to high: viridis for attention (0 .. the frame's max), red-blue for the bias (-m .. m)
SEQUENTIAL = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], float)
DIVERGING = np.array([[33, 102, 172], [247, 247, 247], [178, 24, 43]], float)
PNG_SIGNATURE, PNG_COLOUR_RGB, PNG_COLOUR_RGBA, PNG_FILTER_UP = b"\x89PNG\r\n\x1a\n", 2, 6, 2   # the format's codes


def _png_chunk(kind, data):
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def _png_header(h, w, colour=2):
    return _png_chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, colour, 0, 0, 0))   # 8 bit, no interlace


def _png_image_data(pixels, level=-1):
    """The zlib stream (at compression `level`) of an (h, w, 3 or 4) uint8 image, every row 'Up'-filtered."""
    h, w, c = pixels.shape
    rows = np.ascontiguousarray(pixels, dtype=np.uint8).reshape(h, w * c)
    up = rows.copy()
    up[1:] -= rows[:-1]                                                   # uint8: differences mod 256
    return zlib.compress(np.concatenate([np.full((h, 1), PNG_FILTER_UP, np.uint8), up], 1).tobytes(), level)


def png_bytes(rgb):
    """(h, w, 3) uint8 image -> a PNG file (8-bit RGB), written with zlib and struct so that the
    report needs no imaging library."""
    return PNG_SIGNATURE + _png_header(*rgb.shape[:2]) + _png_chunk(b"IDAT", _png_image_data(rgb)) + _png_chunk(b"IEND", b"")


def apng_bytes(frames, delay_ms, tolerance=0):
    """(F, h, w, 3) uint8 frames -> an animated PNG (APNG: browsers play it, other viewers show the
    first frame), each frame shown delay_ms, looping. After the first, each frame is stored as the
    rectangle of pixels that changed by more than `tolerance` (per channel) from what is shown,
    the others in it transparent, drawn over the last (tolerance > 0: lossy, smaller)."""
    F, h, w, _ = frames.shape
    out = [PNG_SIGNATURE, _png_header(h, w, PNG_COLOUR_RGBA), _png_chunk(b"acTL", struct.pack(">II", F, 0))]  # 0: loop
    opaque = np.concatenate([frames, np.full((F, h, w, 1), 255, np.uint8)], -1)   # (F, h, w, 4)
    shown = frames[0].astype(np.int16)                                     # (h, w, 3) what a viewer shows
    for i in range(F):
        changed = np.ones((h, w), bool) if i == 0 else (np.abs(frames[i] - shown) > tolerance).any(-1)   # (h, w)
        shown[changed] = frames[i][changed]
        ys, xs = np.nonzero(changed) if changed.any() else ([0], [0])
        y0, y1, x0, x1 = min(ys), max(ys) + 1, min(xs), max(xs) + 1
        part = opaque[i, y0:y1, x0:x1] * changed[y0:y1, x0:x1, None]          # unchanged: (0, 0, 0, 0)
        # fcTL: sequence, size, offset, delay delay_ms / 1000 s, dispose none, blend source (first) / over
        control = struct.pack(">IIIIIHHBB", max(2 * i - 1, 0), x1 - x0, y1 - y0, x0, y0, int(round(delay_ms)), 1000,
                              0, int(i > 0))
        data = _png_image_data(part.astype(np.uint8), 9)
        out += [_png_chunk(b"fcTL", control),
                _png_chunk(b"IDAT", data) if i == 0 else _png_chunk(b"fdAT", struct.pack(">I", 2 * i) + data)]
    return b"".join(out) + _png_chunk(b"IEND", b"")


def png_uri(png):
    """A PNG file as a data: URI, for <img src> and SVG <image href>."""
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


def colours(values, stops):
    """values in [0, 1] (clipped), any shape -> (..., 3) uint8, interpolated between the colour stops."""
    at = np.linspace(0.0, 1.0, len(stops))
    v = np.clip(np.nan_to_num(np.asarray(values, float)), 0.0, 1.0)
    return np.stack([np.interp(v, at, stops[:, c]) for c in range(3)], -1).round().astype(np.uint8)


def heatmap_svg(matrix, value_range, stops, title, labels=None, blocks=(), cell=MAP_SMALL_CELL):
    """A (T', T') matrix as an SVG heatmap: one `cell`-px square per token pair (row: the query
    token, column: the key token), coloured by `stops` over value_range = (low, high); the token
    names left and above where `labels` are given, thin lines where a block of tokens begins, and
    a colour bar with its range below."""
    m = np.asarray(matrix, dtype=np.float64)
    low, high = value_range
    image = colours((m - low) / max(high - low, 1e-12), stops)                         # (T', T', 3)
    image = np.repeat(np.repeat(image, cell, 0), cell, 1)
    side, margin = m.shape[0] * cell, (MAP_LABEL_SPACE if labels else 0)
    x0, y0 = margin, MAP_TITLE_SPACE + margin                                         # the map's corner
    width, height = x0 + side + 2, y0 + side + MAP_BAR_SPACE
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" font-family="sans-serif">',
           f'<text x="{x0}" y="{MAP_TITLE_SPACE - 4}" font-size="10">{xml_escape(title)}</text>',
           f'<image x="{x0}" y="{y0}" width="{side}" height="{side}" href="{png_uri(png_bytes(image))}"/>']
    for i, name in enumerate(labels or ()):
        c = (i + 0.5) * cell
        out.append(f'<text x="{x0 - 2}" y="{y0 + c:.1f}" font-size="{MAP_FONT}" text-anchor="end" '
                   f'dominant-baseline="middle">{xml_escape(name)}</text>')
        out.append(f'<text transform="translate({x0 + c:.1f},{y0 - 2}) rotate(-90)" font-size="{MAP_FONT}" '
                   f'dominant-baseline="middle">{xml_escape(name)}</text>')
    for b in blocks:
        out.append(f'<path d="M{x0 + b * cell},{y0}v{side}M{x0},{y0 + b * cell}h{side}" stroke="#fff" '
                   f'stroke-width="0.7"/>')
    bar = np.repeat(colours(np.linspace(0, 1, COLOUR_BAR_STEPS), stops)[None], 2, 0)  # (2, steps, 3)
    out.append(f'<image x="{x0}" y="{y0 + side + 3}" width="{side}" height="6" preserveAspectRatio="none" '
               f'href="{png_uri(png_bytes(bar))}"/>')
    out.append(f'<text x="{x0}" y="{height - 2}" font-size="8">{low:.3g}</text>')
    out.append(f'<text x="{x0 + side}" y="{height - 2}" font-size="8" text-anchor="end">{high:.3g}</text>')
    out.append("</svg>")
    return "\n".join(out)
