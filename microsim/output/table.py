"""Plain-text tables for the terminal."""
import numpy as np



def fmt(v, digits=3, missing="None", nan="nan"):
    """One table cell, the project's one number format: `missing` for None, yes/no for a flag, an
    integer as is, a float with `digits` decimals (3 significant digits from 1e5 up), `nan` for NaN."""
    if v is None:
        return missing
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if v != v:
            return nan
        return f"{v:.{digits}f}" if abs(v) < 1e5 else f"{v:.3g}"
    return str(v)


def render(header, rows, title=""):
    """Aligned columns, first column left-aligned, the rest right-aligned."""
    cells = [[str(h) for h in header]] + [[fmt(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    line = lambda r: "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
    out = []
    if title:
        out.append(title)
    out.append(line(cells[0]))
    out.append("  ".join("-" * w for w in widths))
    out += [line(r) for r in cells[1:]]
    return "\n".join(out)


def relative_change(new, base):
    """Percentage change of new against base."""
    return 100.0 * (new - base) / base if base else float("nan")
