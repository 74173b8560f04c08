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
from dataclasses import replace
from pathlib import Path

from clients.client import BrdpnClient, ServiceError
from clients.robot_cell import (
    TABLE_LEGEND,
    CellConfig,
    CellReport,
    add_cell_options,
    cell_config,
    format_table,
    run_cell,
)
from service.local import endpoint, free_port, spawn_service, stop, wait_health

log = logging.getLogger("brdpn.demo")


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``brdpn-demo``."""
    p = argparse.ArgumentParser(prog="brdpn-demo", description=__doc__.splitlines()[0])
    p.add_argument(
        "--model", default="default-mixed",
        help="model the service serves: a shipped name (default-mixed, default-fixed) or a "
        "checkpoint path stem (default default-mixed); the scene's joints are of the types "
        "it knows (a fixed-joint model gets fixed joints only)",
    )  # fmt: skip
    add_cell_options(p, objects=5, pushes=6)
    p.add_argument(
        "--out", default="out",
        help="folder for the plot (demo_robot_cell.png) and the service log "
        "(demo-service.log) (default out)",
    )  # fmt: skip
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(levelname)s %(message)s")
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        cfg = cell_config(args, plot=out / "demo_robot_cell.png")
    except (OSError, ValueError) as e:
        p.error(str(e))
    try:
        report = _run(args.model, out, cfg)
    except (TimeoutError, ServiceError) as e:
        service_log, last = out / "demo-service.log", ""
        if isinstance(e, TimeoutError) and "exited" in str(e):  # its own last word: the
            try:  # reason it stopped (a missing checkpoint, a port taken, ...)
                lines = service_log.read_text(errors="replace").strip().splitlines()
                last = next((ln.strip() for ln in reversed(lines) if ln.strip()), "")
            except OSError:
                pass
        log.error("%s%s; the service log is %s", e, f" ({last})" if last else "", service_log)
        return 2
    except KeyboardInterrupt:
        log.error("interrupted (the service was stopped)")
        return 130
    print(format_table(report))
    print(TABLE_LEGEND)
    print(f"plot saved to {report.plot}; service log in {out / 'demo-service.log'}")
    return 0


def _run(model_name: str, out: Path, cfg: CellConfig) -> CellReport:
    """Start the service, run the cell on it, stop the service."""
    t_start = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="brdpn-demo-") as state:
        port = free_port()
        log.info("starting brdpn-service (model %s) on %s", model_name, endpoint(port))
        log_path = out / "demo-service.log"
        log_path.unlink(missing_ok=True)  # this run's service only
        proc = spawn_service(Path(state), port, model=model_name, log_path=log_path)
        try:
            wait_health(port, timeout=120, proc=proc)
            with BrdpnClient(connect=[endpoint(port)], timeout=60) as c:
                model = c.info().models[0]
                if model.trained:
                    log.info("service ready: model %s (%s)", model.name, model.version)
                elif model_name.startswith("untrained"):
                    log.warning("an UNTRAINED model, as asked: the numbers are meaningless")
                else:
                    log.warning(
                        "NO TRAINED WEIGHTS: the shipped model %r could not be loaded (the "
                        "service log says why), so the service fell back to an UNTRAINED "
                        "model (%s); beliefs and predictions below are meaningless",
                        model_name,
                        model.version,
                    )
                # a scene the model can describe: fixed joints only for a fixed-joint model
                kinds = set(model.joint_classes) - {"none"}
                cfg = replace(cfg, variant="fixed" if kinds <= {"fixed"} else "mixed")
                report = run_cell(c, cfg)
        finally:
            stop(proc)
    log.info("demo took %.1f s", time.monotonic() - t_start)
    return report


if __name__ == "__main__":
    sys.exit(main())
