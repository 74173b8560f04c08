"""``brdpn-client``: the belief service from the shell; prints JSON, plots predictions.

    brdpn-client info
    brdpn-client health                       # exit 3 when no instance answers
    brdpn-client instances
    brdpn-client create --scene scene.json    # {"object_ids", "diameters", "positions", ...}
    brdpn-client observe SID --frames frames.json [--new-push]   # {"t", "positions", "pusher"}
    brdpn-client belief SID
    brdpn-client predict SID --straight 0,0,0.3,0,0.15 [--straight ...] [--path path.json]
                         [--n-hypotheses 8] [--seed 0] [--plot out/pred.png]
    brdpn-client plan SID [--mode task|explore|auto] [--goal goal.json] [--q-start q0,...,q5]
                      [--sample-budget 32] [--time-budget 2] [--seed 0] [--pushes-left K]
                      [--n-pushes 1] [--n-hypotheses 8] [--n-alternatives 3]
                      [--risk-aversion 0.5] [--speed 0.2] [--full]   # prints a summary
    brdpn-client explore SID [the same options but --mode]   # the most informative push
    brdpn-client list
    brdpn-client close SID

Scene, frames and path files are JSON with the fields of docs/PROTOCOL.md (units SI,
table frame); ``-`` reads standard input. Errors print ``{"error": {code, message,
field}}`` and exit 2 (3 for no answer; code ``bad_input`` when this side's input, such as a
scene file, is missing or malformed). Write ``--straight=-0.2,0,...`` (with ``=``)
when the first number is negative.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np

from clients.client import BrdpnClient, ServiceError
from service import wire


def _jsonable(x: Any) -> Any:
    """Plain JSON values; NaN and infinities (e.g. ``goal_probability`` without a goal)
    become null, so that strict JSON readers (jq) accept the output."""
    if is_dataclass(x) and not isinstance(x, type):
        return {k: _jsonable(v) for k, v in asdict(x).items()}
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist()) if x.dtype.kind == "f" else x.tolist()
    if isinstance(x, np.generic):
        return _jsonable(x.item())
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


def _read_json(path: str) -> Any:
    text = sys.stdin.read() if path == "-" else Path(path).read_text()
    return json.loads(text)


def _scene(obj: dict[str, Any]) -> wire.Scene:
    priors = tuple(
        wire.Prior(p["a"], p["b"], p.get("known"), tuple(p.get("forbidden", ())))
        for p in obj.get("priors", ())
    )
    return wire.Scene(
        tuple(obj["object_ids"]),
        np.asarray(obj["diameters"], float),
        np.asarray(obj["positions"], float),
        float(obj.get("pusher_diameter", 0.10)),
        priors,
    )


def _straight(spec: str) -> wire.StraightPush:
    try:
        x0, y0, x1, y1, v = (float(s) for s in spec.split(","))
    except ValueError:
        raise SystemExit(f"--straight: expected x0,y0,x1,y1,speed, got {spec!r}") from None
    return wire.StraightPush((x0, y0), (x1, y1), v)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="brdpn-client", description="BRDPN belief service client")
    p.add_argument("--connect", action="append", help="endpoint (default tcp/127.0.0.1:7447)")
    p.add_argument(
        "--zenoh-config",
        default=os.environ.get("BRDPN_CLIENT_ZENOH_CONFIG"),
        help="Zenoh JSON5 config file of this client (env BRDPN_CLIENT_ZENOH_CONFIG)",
    )
    p.add_argument("--prefix", default=wire.PROTOCOL)
    p.add_argument("--timeout", type=float, default=10.0, help="seconds per query")
    p.add_argument("--instance", help="address one instance (info, health, create)")
    sub = p.add_subparsers(dest="cmd", required=True)
    sub.add_parser("info")
    sub.add_parser("health")
    sub.add_parser("instances")
    sub.add_parser("list")
    c = sub.add_parser("create")
    c.add_argument("--scene", required=True, help="scene JSON file or -")
    for name in ("observe", "belief", "predict", "plan", "explore", "close"):
        s = sub.add_parser(name)
        s.add_argument("session_id")
        if name == "observe":
            s.add_argument("--frames", required=True, help="frames JSON file or -")
            s.add_argument(
                "--new-push",
                action="store_true",
                help="these frames begin a new push (pusher out of contact since the last frame)",
            )
        if name in ("plan", "explore"):
            if name == "plan":
                s.add_argument("--mode", choices=("task", "explore", "auto"), default="auto")
            s.add_argument("--goal", help="goal JSON file (object ids, metres) or -")
            s.add_argument("--q-start", help="arm joints, radians, comma-separated (default: rest)")
            s.add_argument(
                "--sample-budget", type=int, help="candidates to score (with or without a time)"
            )
            s.add_argument(
                "--time-budget", type=float, help="seconds (default 2 unless --sample-budget)"
            )
            s.add_argument("--seed", type=int, default=0)
            s.add_argument("--n-pushes", type=int, default=wire.PlanQuery.n_pushes)
            s.add_argument("--n-hypotheses", type=int, default=wire.PlanQuery.n_hypotheses)
            s.add_argument("--n-alternatives", type=int, default=wire.PlanQuery.n_alternatives)
            s.add_argument("--risk-aversion", type=float, default=wire.PlanQuery.risk_aversion)
            s.add_argument(
                "--speed", type=float, default=wire.PlanQuery.speed, help="push speed, m/s"
            )
            s.add_argument(
                "--pushes-left", type=int, help="pushes still allowed for this goal (auto mode)"
            )
            s.add_argument("--full", action="store_true", help="print the whole result")
        if name == "predict":
            s.add_argument("--straight", action="append", default=[], help="x0,y0,x1,y1,speed")
            s.add_argument(
                "--path", action="append", default=[], help='JSON {"t": [...], "xy": [...]}'
            )
            s.add_argument("--n-hypotheses", type=int, default=8)
            s.add_argument("--seed", type=int, default=0)
            s.add_argument("--plot", help="save a PNG of the prediction here")
            s.add_argument(
                "--summary", action="store_true", help="print final positions only, not every frame"
            )
    return p


def run(args: argparse.Namespace, c: BrdpnClient) -> Any:
    """Execute one parsed command; returns what to print."""
    if args.cmd == "info":
        return c.info(args.instance)
    if args.cmd == "health":
        return c.health(args.instance)
    if args.cmd == "instances":
        return {"instances": c.instances()}
    if args.cmd == "list":
        return {"sessions": c.list_sessions()}
    if args.cmd == "create":
        return c.create(_scene(_read_json(args.scene)), args.instance)
    if args.cmd == "observe":
        f = _read_json(args.frames)
        return c.observe(
            args.session_id,
            wire.Frames(
                np.asarray(f["t"], float),
                np.asarray(f["positions"], float),
                np.asarray(f["pusher"], float),
            ),
            new_push=args.new_push,
        )
    if args.cmd == "belief":
        return c.belief(args.session_id)
    if args.cmd == "close":
        return c.close_session(args.session_id)
    if args.cmd in ("plan", "explore"):
        return _plan(args, c)
    cands: list[wire.Candidate] = [_straight(s) for s in args.straight]
    for path in args.path:
        d = _read_json(path)
        cands.append(wire.TimedPath(np.asarray(d["t"], float), np.asarray(d["xy"], float)))
    if not cands:
        raise SystemExit("predict: give at least one --straight or --path")
    reply = c.predict(args.session_id, cands, args.n_hypotheses, args.seed)
    if args.plot:
        from clients.plotting import plot_prediction

        plot_prediction(reply, args.plot, title=args.session_id[:8])
    if args.summary:
        return {
            "session_id": reply.session_id,
            "object_ids": reply.object_ids,
            "final_mean": [cp.mean[-1] for cp in reply.candidates],
            "final_std": [cp.std[-1] for cp in reply.candidates],
            "plot": args.plot,
        }
    return reply


def _plan(args: argparse.Namespace, c: BrdpnClient) -> Any:
    if args.q_start:
        q0 = tuple(float(x) for x in args.q_start.split(","))
    else:
        from planner.ur10 import REST_Q

        q0 = tuple(float(x) for x in REST_Q)
    budget = args.time_budget
    if budget is None and args.sample_budget is None:
        budget = wire.PlanQuery.time_budget_s  # the protocol's default
    q = wire.PlanQuery(
        q_start=q0,
        goal=_read_json(args.goal) if args.goal else None,
        mode="explore" if args.cmd == "explore" else args.mode,
        time_budget_s=budget,
        sample_budget=args.sample_budget,
        seed=args.seed,
        n_hypotheses=args.n_hypotheses,
        n_pushes=args.n_pushes,
        n_alternatives=args.n_alternatives,
        risk_aversion=args.risk_aversion,
        speed=args.speed,
        pushes_left=args.pushes_left,
    )
    reply = (c.explore if args.cmd == "explore" else c.plan)(args.session_id, q)
    if args.full:
        return reply.body
    b = reply.body
    keys = (
        "status",
        "message",
        "mode",
        "mode_reason",
        "expected_cost",
        "info_gain",
        "goal_probability",
        "planning_time_s",
        "n_scored",
        "model_version",
        "seed",
    )
    out = {k: b.get(k) for k in keys}
    out["push"] = b["push"]
    out["trajectory_samples"] = None if b["trajectory"] is None else len(b["trajectory"]["t"])
    return out


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``brdpn-client``."""
    args = _parser().parse_args(argv)
    try:
        client = BrdpnClient(
            connect=args.connect,
            zenoh_config=args.zenoh_config,
            prefix=args.prefix,
            timeout=args.timeout,
        )
    except Exception as e:  # zenoh.open failures (bad config, refused credentials)
        print(json.dumps({"error": {"code": "unavailable", "message": str(e), "field": ""}}))
        return 3
    try:
        with client as c:
            out = run(args, c)
    except ServiceError as e:
        print(json.dumps({"error": {"code": e.code, "message": e.message, "field": e.field}}))
        return 3 if e.code in ("unavailable", "timeout") else 2
    except (OSError, ValueError, KeyError, TypeError, IndexError) as e:
        # this side's input (a file that is missing or not the JSON a command needs): the
        # service was not asked, or did not fail
        msg = f"{type(e).__name__}: {e}"
        print(json.dumps({"error": {"code": "bad_input", "message": msg, "field": ""}}))
        return 2
    print(json.dumps(_jsonable(out), indent=1, allow_nan=False))
    if args.cmd == "health" and getattr(out, "status", "") not in ("ok", "degraded"):
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
