"""``brdpn-demo``: the service with the default model, and the simulated robot cell on it.

Starts ``brdpn-service`` as a separate process on a free loopback port (state in a
temporary directory), waits for its health, runs the simulated robot cell against it over
Zenoh, prints the belief converging and the prediction errors push after push, saves the
plot, stops the service and exits 0. When no trained default weights are shipped yet,
the service falls back to an untrained model and this is said loudly (the numbers are
then meaningless, but every part of the system runs).
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
from pathlib import Path

from clients.client import BrdpnClient
from clients.robot_cell import CellConfig, add_cell_options, format_table, run_cell
from service.local import endpoint, free_port, spawn_service, stop, wait_health

log = logging.getLogger("brdpn.demo")


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``brdpn-demo``."""
    p = argparse.ArgumentParser(prog="brdpn-demo", description=__doc__.splitlines()[0])
    p.add_argument("--model", default="default-mixed")
    add_cell_options(p, objects=5, pushes=6)
    p.add_argument("--out", default="out", help="folder for the plot and the service log")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(levelname)s %(message)s")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="brdpn-demo-") as state:
        port = free_port()
        log.info("starting brdpn-service (model %s) on %s", args.model, endpoint(port))
        proc = spawn_service(Path(state), port, model=args.model, log_path=out / "demo-service.log")
        try:
            wait_health(port, timeout=120, proc=proc)
            with BrdpnClient(connect=[endpoint(port)], timeout=60) as c:
                model = c.info().models[0]
                if model.trained:
                    log.info("service ready: model %s (%s)", model.name, model.version)
                else:
                    log.warning(
                        "NO TRAINED DEFAULT WEIGHTS: the service fell back to an "
                        "UNTRAINED model (%s); beliefs and predictions below are "
                        "meaningless until the shipped weights exist",
                        model.version,
                    )
                cfg = CellConfig(
                    n_objects=args.objects,
                    seed=args.seed,
                    n_pushes=args.pushes,
                    arm=not args.no_arm,
                    policy=args.policy,
                    plot=out / "demo_robot_cell.png",
                )
                report = run_cell(c, cfg)
        finally:
            stop(proc)
    print(format_table(report))
    print(f"plot saved to {report.plot}; service log in {out / 'demo-service.log'}")
    print(f"demo took {time.monotonic() - t_start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
