"""What a benchmark prints and writes: progress lines, table cells, and DIR/name.json beside DIR/name.txt."""
import time
from pathlib import Path

from benchmarks.machine import load_average
from microsim.io import write_json, write_text
from microsim.output.table import fmt

DEFAULT_OUT = Path("out") / "bench"


def log(line):
    """A progress line, printed at once."""
    print(line, flush=True)


def fmt_rate(v):
    """A rate [1/s] in millions with 2 decimals; "-" for none or NaN."""
    return "-" if v is None or v != v else f"{v / 1e6:.2f}"


def fmt_value(v, digits=2, missing="-"):
    """A benchmark table cell: microsim.output.table.fmt with "-" for NaN."""
    return fmt(v, digits, missing, nan="-")


def header_line(m):
    """One line about the machine (a machine.machine_info dict), the first of every .txt."""
    return (f"{m['cpu_model']} | {m['logical_cores']} logical cores | numba {m['numba']} "
            f"({m['numba_threading_layer']}) | numpy {m['numpy']} | threads {m['threads_measured']} | "
            f"load {m['load_average_1_5_15min']}")


def finish(out, name, data, tables, t_start, notes=None, header=None):
    """Print the machine line, the tables and the notes, then write DIR/name.json and DIR/name.txt.

    data gets `notes` (when given), `total_s` and the machine's end-of-run load average;
    header replaces header_line(data["machine"])."""
    if notes is not None:
        data["notes"] = notes
    data["total_s"] = time.perf_counter() - t_start
    data["machine"]["load_average_end_1_5_15min"] = load_average()
    body = "\n\n".join(tables) + "\n"
    if notes is not None:
        body += "".join(f"\n- {n}" for n in notes) + "\n"
    text = (header if header is not None else header_line(data["machine"])) + "\n\n" + body
    print("\n" + text)
    out = Path(out)
    write_json(out / f"{name}.json", data)
    write_text(out / f"{name}.txt", text)
    log(f"wrote {out / (name + '.json')} and {name}.txt ({data['total_s']:.1f} s)")
