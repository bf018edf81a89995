"""Command line: `microsim run`, `microsim sweep`, `microsim scenarios` (docs/architecture.md
contract; the demo and the paper's Figure 3 are `imitation demo` and `imitation gap-recovery`).

The runs themselves are library functions in microsim/batch/runs.py; this module only parses.
"""
import argparse
import sys

from microsim import scenarios
from microsim.cli import tool
from microsim.batch import engine
from microsim.errors import ConfigError
from microsim.config import CONTROLLERS
from microsim.overrides import known_keys
from microsim.batch.runs import build_config, check_grid, run_grid, run_one, run_with_baseline
from microsim.output.table import render


def _controller(text):
    if text in CONTROLLERS and text not in ("policy", "external") or text.startswith("policy:") and len(text) > 7:
        return text
    raise argparse.ArgumentTypeError(f"invalid choice: {text!r} (choose idm, fs, expert or policy:PATH)")


def cmd_scenarios(_args):
    names = scenarios.names()
    cfgs = [scenarios.get(n) for n in names]
    for n in names:
        print(f"{n:14s} {scenarios.describe(n)}")
    print()
    rows = []
    for key in known_keys():
        vals = []
        for c in cfgs:
            obj = c
            for part in key.split("."):
                obj = getattr(obj, part)
            vals.append(obj)
        rows.append([key] + vals)
    print(render(["key"] + list(names), rows, title="parameters and their defaults (set any with --set KEY=VALUE)"))


def cmd_run(args):
    cfg = build_config(args.scenario, args.set, args.controller, args.seed)
    out = args.out or f"out/{cfg.name}" + ("_grid" if args.grid else "")
    if args.engine != "local" and not args.grid:
        raise ConfigError(f"engine={args.engine!r} applies to --grid and `microsim sweep`; a single run is one "
                          "batch, run here (drop --engine, or add --grid)")
    if args.grid:
        check_grid(cfg)
        with engine.get_engine(args.engine, args.address, args.threads) as eng:
            run_grid(cfg, out, args.threads, engine=eng)
    elif cfg.av.controller != "idm" and not args.no_baseline:
        run_with_baseline(cfg, out, plot=not args.no_plot, threads=args.threads)
    else:
        run_one(cfg, out, plot=not args.no_plot, threads=args.threads)


def cmd_sweep(args):
    from microsim.batch.sweep import sweep
    sweep(args.scenario, args.vary, args.set, args.controller, args.seeds, args.out,
          lambda: engine.get_engine(args.engine, args.address, args.threads), args.batch, args.plot)


def main(argv=None):
    tool.prepare_process()
    ap, sub = tool.parser("microsim", "Batched numba traffic microsimulator")
    r = sub.add_parser("run", help="simulate a preset scenario")
    r.add_argument("scenario", choices=scenarios.names())
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config field")
    r.add_argument("--controller", type=_controller, metavar="{idm,fs,expert,policy:PATH}",
                   help="AV controller (idm = all-human baseline; policy:PATH = a learned policy file)")
    r.add_argument("--seed", type=int)
    r.add_argument("--out", help="output folder (default out/SCENARIO)")
    r.add_argument("--no-plot", action="store_true", help="skip the time-space diagram")
    r.add_argument("--grid", action="store_true", help="all 27 (inflow, end speed) cells as one batch")
    r.add_argument("--no-baseline", action="store_true",
                   help="with a controller, skip the all-human baseline run beside it")
    r.add_argument("--threads", type=int, help="numba threads (default: all cores; with ray: of each task)")
    engine.add_arguments(r)
    r.set_defaults(fn=cmd_run)
    w = sub.add_parser("sweep", help="the product of varied config values x seeds, in shared batches")
    w.add_argument("scenario", choices=scenarios.names())
    w.add_argument("--vary", action="append", default=[], metavar="KEY=V1,V2,...",
                   help="a config key and its values; several --vary give their product")
    w.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config field")
    w.add_argument("--controller", action="append", default=[], type=_controller,
                   metavar="{idm,fs,expert,policy:PATH}", help="AV controller; repeat it to sweep controllers")
    w.add_argument("--seeds", type=int, default=1, help="seeds 0..N-1 of every combination (default 1)")
    w.add_argument("--batch", type=int, default=27, help="scenarios per batch, one engine task (default 27)")
    w.add_argument("--plot", action="append", default=[], metavar="KEY1,KEY2,METRIC",
                   help="heatmap of METRIC over two varied keys (mean over the rest and the seeds)")
    w.add_argument("--out", help="output folder (default out/sweep_SCENARIO); a rerun skips the runs done there")
    w.add_argument("--threads", type=int, help="numba threads (default: all cores; with ray: of each task)")
    engine.add_arguments(w)
    w.set_defaults(fn=cmd_sweep)
    s = sub.add_parser("scenarios", help="list presets and their parameters")
    s.set_defaults(fn=cmd_scenarios)
    return tool.run(ap, argv)


if __name__ == "__main__":
    sys.exit(main())
