"""``brdpn-client``: the belief service from the shell; prints JSON, plots predictions.

    brdpn-client info
    brdpn-client health                       # exit 3 when no instance answers
    brdpn-client instances                    # exit 1 when none is found
    brdpn-client create --scene scene.json    # {"object_ids", "diameters", "positions", ...}
    brdpn-client observe SID --frames frames.json [--new-push] [--summary]   # {"t", ...}
    brdpn-client belief SID [--summary]       # --summary: per pair its likeliest type only
    brdpn-client predict SID --straight 0,0,0.3,0,0.15 [--straight ...] [--path path.json]
                         [--n-hypotheses 8] [--seed 0] [--plot out/pred.png]
                         [--scene scene.json]   # the create file: objects' outlines in the plot
    brdpn-client plan SID [--mode task|explore|auto] [--goal goal.json] [--q-start q0,...,q5]
                      [--qd-start v0,...,v5] [--qdd-start a0,...,a5]
                      [--sample-budget 32] [--time-budget 2] [--seed 0] [--pushes-left K]
                      [--n-pushes 1] [--n-hypotheses 8] [--n-alternatives 3]
                      [--risk-aversion 0.5] [--speed 0.2] [--full]   # prints a summary
    brdpn-client explore SID [the same options but --mode]   # the most informative push
    brdpn-client list
    brdpn-client close SID

Scene, frames and path files are JSON with the fields of docs/PROTOCOL.md (units SI,
table frame); ``-`` reads standard input. Errors print ``{"error": {code, message,
field}}`` and exit 2 (3 for no answer; code ``bad_input`` when this side's input, such as a
scene file or an option, is missing or malformed). Number lists may start with a minus
sign (``--q-start -1.79,-1.38,...``). ``plan`` and ``explore`` exit 1 when they found no
push (the reply is printed all the same).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
import zenoh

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


class BadInputError(ValueError):
    """This side's input (an option, a file) is wrong: printed as ``bad_input`` naming
    ``field`` (the option), exit 2; the service was not asked."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field
        self.message = message


def _read_json(path: str, option: str, fields: tuple[str, ...] | None = None) -> Any:
    """The JSON object in file ``path`` (``-``: standard input) given to ``option``;
    with ``fields``, an object with no other keys."""
    name = "standard input" if path == "-" else path
    try:
        text = sys.stdin.read() if path == "-" else Path(path).read_text()
    except OSError as e:
        raise BadInputError(option, f"cannot read {name}: {e.strerror or e}") from None
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as e:
        raise BadInputError(option, f"{name} is not JSON: {e}") from None
    if fields is not None:
        if not isinstance(obj, dict):
            raise BadInputError(option, f"{name}: expected a JSON object, got {type(obj).__name__}")
        unknown = sorted(set(obj) - set(fields))
        if unknown:
            raise BadInputError(option, f"{name}: unknown fields {unknown} (known: {list(fields)})")
    return obj


def _array(obj: dict[str, Any], key: str, option: str, ndim: int) -> np.ndarray:
    """``obj[key]`` as a float array of ``ndim`` dimensions (nested lists of numbers)."""
    if key not in obj:
        raise BadInputError(option, f"missing field {key!r}")
    try:
        a = np.asarray(obj[key], dtype=float)
    except (TypeError, ValueError):
        raise BadInputError(option, f"{key}: expected nested lists of numbers") from None
    if a.ndim != ndim:
        raise BadInputError(option, f"{key}: expected {ndim} dimension(s), got shape {a.shape}")
    return a


def _strings(v: Any, what: str, option: str) -> tuple[str, ...]:
    if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
        raise BadInputError(option, f"{what}: expected a list of strings, got {json.dumps(v)[:60]}")
    return tuple(v)


SCENE_FIELDS = ("object_ids", "diameters", "positions", "pusher_diameter", "priors")
PRIOR_FIELDS = ("a", "b", "known", "forbidden")
FRAME_FIELDS = ("t", "positions", "pusher", "new_push")
PATH_FIELDS = ("t", "xy")


def _scene(obj: dict[str, Any], option: str = "--scene") -> wire.Scene:
    """A scene file's object (`SCENE_FIELDS`) as a `wire.Scene`."""
    priors = []
    raw = obj.get("priors", [])
    if not isinstance(raw, list):
        raise BadInputError(option, "priors: expected a list of objects")
    for k, pr in enumerate(raw):
        if not isinstance(pr, dict) or set(pr) - set(PRIOR_FIELDS):
            msg = f"priors[{k}]: expected an object with {list(PRIOR_FIELDS)}"
            raise BadInputError(option, msg)
        known = pr.get("known")
        if known is not None and not isinstance(known, str):
            raise BadInputError(option, f"priors[{k}].known: expected a joint type name")
        forbidden = _strings(pr.get("forbidden", []), f"priors[{k}].forbidden", option)
        priors.append(wire.Prior(str(pr.get("a", "")), str(pr.get("b", "")), known, forbidden))
    pusher = obj.get("pusher_diameter", 0.10)
    if isinstance(pusher, bool) or not isinstance(pusher, (int, float)):
        raise BadInputError(option, "pusher_diameter: expected a number (metres)")
    return wire.Scene(
        _strings(obj.get("object_ids"), "object_ids", option),
        _array(obj, "diameters", option, 1),
        _array(obj, "positions", option, 2),
        float(pusher),
        tuple(priors),
    )


def _straight(spec: str) -> wire.StraightPush:
    try:
        x0, y0, x1, y1, v = (float(s) for s in spec.split(","))
    except ValueError:
        raise BadInputError(
            "--straight", f"expected x0,y0,x1,y1,speed (m, m, m, m, m/s), got {spec!r}"
        ) from None
    return wire.StraightPush((x0, y0), (x1, y1), v)


SESSION_OPS = ("observe", "belief", "predict", "plan", "explore", "close")
GOAL_FIELDS = ("targets", "groups", "keep_out", "still", "still_tolerance")
_HELP = {
    "info": "service and protocol version, models, limits, load",
    "health": "status of one instance (exit 3 when none answers)",
    "instances": "ids of the live instances (liveliness tokens)",
    "list": "every session of every instance",
    "create": "create a belief session for a scene; prints the reply: the session's info "
    "(its session_id first) and its keys",
    "observe": "append observed frames; prints the belief",
    "belief": "per pair: joint-type probabilities, entropy, most likely type",
    "predict": "predicted object tracks for candidate pusher paths, with their spread",
    "plan": "plan the next push(es) toward a goal: a UR10 joint trajectory",
    "explore": "the most informative push (resolves uncertain joints)",
    "close": "close a session (its stored log is removed)",
}


_PLAN_NUMBERS: tuple[tuple[str, type, float, str], ...] = (
    ("--n-pushes", int, wire.PlanQuery.n_pushes, "pushes planned ahead, 1-8"),
    ("--n-hypotheses", int, wire.PlanQuery.n_hypotheses, "joint hypotheses drawn from the belief"),
    ("--n-alternatives", int, wire.PlanQuery.n_alternatives, "ranked alternatives, 0-32"),
    ("--risk-aversion", float, wire.PlanQuery.risk_aversion,
     "score = mean cost + this x its spread across hypotheses"),
    ("--speed", float, wire.PlanQuery.speed, "push speed, m/s"),
)  # fmt: skip
"""plan / explore options: flag, type, default, help."""


class _Parser(argparse.ArgumentParser):
    """argparse with the CLI's JSON error (and the usage on stderr), exit 2."""

    def error(self, message: str) -> NoReturn:
        self.print_usage(sys.stderr)
        _error("bad_input", message, _option_named(message))
        raise SystemExit(2)


_NAMED = (
    re.compile(r"^argument ([^\s:]+)"),  # argument --speed: invalid ... (-h/--help: --help)
    re.compile(r"^the following arguments are required: ([^\s,]+)"),
    re.compile(r"^unrecognized arguments: (\S+)"),
    re.compile(r"^ambiguous option: (-[^\s=]+)"),
)


def _option_named(message: str) -> str:
    """The option (or positional) an argparse error message is about, '' if none."""
    for pattern in _NAMED:
        m = pattern.match(message)
        if m:
            return m.group(1).split("/")[-1]
    return ""


VECTOR_OPTIONS = ("--straight", "--q-start", "--qd-start", "--qdd-start")
"""Options whose value is a comma-separated list of numbers."""

_NUMBERS = re.compile(r"^-(\.?\d|inf|nan)", re.IGNORECASE)


def _attach_negative_lists(argv: list[str]) -> list[str]:
    """``--q-start -1.79,...`` -> ``--q-start=-1.79,...``: argparse takes a value that
    starts with a minus sign for an option unless it is attached."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        if argv[i] == "--":  # the rest are positionals, as they are
            return out + argv[i:]
        if argv[i] in VECTOR_OPTIONS and i + 1 < len(argv) and _NUMBERS.match(argv[i + 1]):
            out.append(f"{argv[i]}={argv[i + 1]}")
            i += 2
        else:
            out.append(argv[i])
            i += 1
    return out


def _parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="brdpn-client",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--connect", action="append",
        help="Zenoh endpoint of the service, <proto>/<address> (default tcp/127.0.0.1:7447)",
    )  # fmt: skip
    p.add_argument(
        "--zenoh-config",
        default=os.environ.get("BRDPN_CLIENT_ZENOH_CONFIG"),
        help="Zenoh JSON5 config file of this client (env BRDPN_CLIENT_ZENOH_CONFIG)",
    )
    p.add_argument(
        "--prefix", default=os.environ.get("BRDPN_PREFIX", wire.PROTOCOL),
        help="the service's key prefix (env BRDPN_PREFIX; default brdpn/v1)",
    )  # fmt: skip
    p.add_argument("--timeout", type=float, default=10.0, help="seconds per query")
    p.add_argument("--instance", help="address one instance (info, health, create, list)")
    p.add_argument(
        "--instance-of", metavar="STATE_DIR",
        help="address the instance serving this state directory (the id in its INSTANCE "
        "file; what a container's health check uses)",
    )  # fmt: skip
    sub = p.add_subparsers(dest="cmd", required=True, metavar="command")
    for name in ("info", "health", "instances", "list"):
        sub.add_parser(name, help=_HELP[name], description=_HELP[name])
    c = sub.add_parser("create", help=_HELP["create"], description=_HELP["create"])
    c.add_argument(
        "--scene", required=True,
        help='scene JSON file or - : {"object_ids": [str], "diameters": [m], "positions": '
        '[[x, y], ...] (m, table frame), "pusher_diameter": m (default 0.10), "priors": '
        '[{"a": id, "b": id, "known": type} | {"a", "b", "forbidden": [type, ...]}]}',
    )  # fmt: skip
    for name in SESSION_OPS:
        s = sub.add_parser(name, help=_HELP[name], description=_HELP[name])
        s.add_argument("session_id", help="32 hex digits, as create printed")
        if name == "observe":
            s.add_argument(
                "--frames", required=True,
                help='frames JSON file or - : {"t": [s], "positions": [[[x, y] per object] per '
                'frame] (m, the scene\'s object order), "pusher": [[x, y] per frame], '
                '"new_push": bool (optional)}',
            )  # fmt: skip
            s.add_argument(
                "--new-push",
                action="store_true",
                help="these frames begin a new push (pusher out of contact since the last frame)",
            )
        if name in ("observe", "belief"):
            s.add_argument(
                "--summary", action="store_true",
                help="per pair only its most likely type, that type's probability and the "
                "entropy (not the N x N x C arrays)",
            )  # fmt: skip
        if name in ("plan", "explore"):
            if name == "plan":
                s.add_argument(
                    "--mode", choices=("task", "explore", "auto"), default="auto",
                    help="task and auto need --goal (default auto: explores only when the "
                    "uncertainty matters for the goal)",
                )  # fmt: skip
            s.add_argument(
                "--goal",
                help='goal JSON file or - : {"targets": [{"object": id, "position": [x, y], '
                '"tolerance": m}], "groups": [{"objects": [id], "region": {"lo": [x, y], '
                '"hi": [x, y]}}], "keep_out": [{"lo", "hi"}], "still": [id], '
                '"still_tolerance": m} (docs/PROTOCOL.md, PlanQuery)',
            )
            s.add_argument("--q-start", help="arm joints, radians, comma-separated (default: rest)")
            s.add_argument(
                "--qd-start", help="arm joint velocities, rad/s, comma-separated (default: 0)"
            )
            s.add_argument(
                "--qdd-start",
                help="arm joint accelerations, rad/s^2, comma-separated (default: 0)",
            )
            s.add_argument(
                "--sample-budget", type=int, help="candidates to score (with or without a time)"
            )
            s.add_argument(
                "--time-budget", type=float, help="seconds (default 2 unless --sample-budget)"
            )
            s.add_argument("--seed", type=int, default=0, help="the planner's seed (default 0)")
            for flag, kind, default, text in _PLAN_NUMBERS:
                s.add_argument(flag, type=kind, default=default, help=f"{text} (default {default})")
            s.add_argument(
                "--pushes-left", type=int, help="pushes still allowed for this goal (auto mode)"
            )
            s.add_argument("--full", action="store_true", help="print the whole result")
        if name == "predict":
            s.add_argument(
                "--straight", action="append", default=[],
                help="a straight push x0,y0,x1,y1,speed (m, m/s; repeatable)",
            )  # fmt: skip
            s.add_argument(
                "--path", action="append", default=[],
                help='a timed path JSON file: {"t": [s], "xy": [[x, y], ...]} (repeatable)',
            )  # fmt: skip
            s.add_argument(
                "--n-hypotheses", type=int, default=8,
                help="joint hypotheses drawn from the belief (default 8)",
            )  # fmt: skip
            s.add_argument("--seed", type=int, default=0, help="the hypotheses' seed")
            s.add_argument("--plot", help="save a PNG of the prediction here")
            s.add_argument(
                "--scene",
                help="with --plot: the scene file the session was created from; its "
                "diameters draw the objects' and the pusher's outlines",
            )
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
        return {"sessions": c.list_sessions(args.instance)}
    if args.cmd == "create":
        return c.create(_scene(_read_json(args.scene, "--scene", SCENE_FIELDS)), args.instance)
    if args.cmd == "observe":
        f = _read_json(args.frames, "--frames", FRAME_FIELDS)
        new_push = f.get("new_push", False)
        if not isinstance(new_push, bool):
            raise BadInputError("--frames", "new_push: expected true or false")
        reply = c.observe(
            args.session_id,
            wire.Frames(
                _array(f, "t", "--frames", 1),
                _array(f, "positions", "--frames", 3),
                _array(f, "pusher", "--frames", 2),
            ),
            new_push=args.new_push or new_push,
        )
        return _belief_out(reply, args.summary)
    if args.cmd == "belief":
        return _belief_out(c.belief(args.session_id), args.summary)
    if args.cmd == "close":
        return c.close_session(args.session_id)
    if args.cmd in ("plan", "explore"):
        return _plan(args, c)
    cands: list[wire.Candidate] = [_straight(s) for s in args.straight]
    for path in args.path:
        d = _read_json(path, "--path", PATH_FIELDS)
        cands.append(wire.TimedPath(_array(d, "t", "--path", 1), _array(d, "xy", "--path", 2)))
    if not cands:
        raise BadInputError("--straight", "predict: give at least one --straight or --path")
    scene = None
    if args.scene:  # read before asking, so that a bad file costs no query
        if not args.plot:
            raise BadInputError("--scene", "predict: --scene only draws outlines with --plot")
        scene = _scene(_read_json(args.scene, "--scene", SCENE_FIELDS))
    reply = c.predict(args.session_id, cands, args.n_hypotheses, args.seed)
    plot = None
    if args.plot:
        from clients.plotting import plot_prediction

        if scene is not None and tuple(scene.object_ids) != tuple(reply.object_ids):
            raise BadInputError(
                "--scene",
                f"object ids {list(scene.object_ids)} are not the session's "
                f"{list(reply.object_ids)}",
            )
        plot = str(
            plot_prediction(
                reply,
                args.plot,
                diameters=None if scene is None else np.asarray(scene.diameters),
                pusher_diameter=None if scene is None else scene.pusher_diameter,
                title=args.session_id[:8],
            )
        )
    if args.summary:
        return {
            "session_id": reply.session_id,
            "object_ids": reply.object_ids,
            "final_mean": [cp.mean[-1] for cp in reply.candidates],
            "final_std": [cp.std[-1] for cp in reply.candidates],
            "plot": plot,
        }
    return reply


def _belief_out(reply: wire.BeliefReply, summary: bool) -> Any:
    """The reply, or with ``summary`` one line per pair: its most likely type, that type's
    probability and the pair's entropy (bits)."""
    if not summary:
        return reply
    classes = list(reply.joint_classes)
    return {
        "session_id": reply.session_id, "n_frames": reply.n_frames,
        "frames_received": reply.frames_received, "joint_classes": classes,
        "pairs": [
            {"a": pb.a, "b": pb.b, "most_likely": pb.most_likely,
             "p": pb.probabilities[classes.index(pb.most_likely)],
             "entropy_bits": pb.entropy_bits}
            for pb in reply.pairs
        ],
    }  # fmt: skip


def _joint_values(text: str, flag: str, unit: str) -> tuple[float, ...]:
    """``"a,b,..."`` -> floats; `BadInputError` naming ``flag`` otherwise. Shapes: -> (D,)"""
    try:
        return tuple(float(x) for x in text.split(","))
    except ValueError:
        msg = f"expected {unit}, comma-separated, got {text!r}"
        raise BadInputError(flag, msg) from None


def _plan(args: argparse.Namespace, c: BrdpnClient) -> Any:
    if args.q_start:
        q0 = _joint_values(args.q_start, "--q-start", "radians")
    else:
        from planner.ur10 import REST_Q

        q0 = tuple(float(x) for x in REST_Q)
    budget = args.time_budget
    if budget is None and args.sample_budget is None:
        budget = wire.PlanQuery.time_budget_s  # the protocol's default
    q = wire.PlanQuery(
        q_start=q0,
        goal=_read_json(args.goal, "--goal", GOAL_FIELDS) if args.goal else None,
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
        qd_start=_joint_values(args.qd_start, "--qd-start", "rad/s") if args.qd_start else None,
        qdd_start=(
            _joint_values(args.qdd_start, "--qdd-start", "rad/s^2") if args.qdd_start else None
        ),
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
    if b["push"] is not None and b.get("pred_mean") is not None:  # where the objects end up
        final = np.asarray(b["pred_mean"])[-1]
        out["pred_final"] = dict(zip(b.get("object_ids", []), final.tolist(), strict=False))
    out["trajectory_samples"] = None if b["trajectory"] is None else len(b["trajectory"]["t"])
    return out


def _check_args(args: argparse.Namespace) -> None:
    """Refuse malformed options before anything is opened (`BadInputError`)."""
    args.prefix = str(args.prefix).strip("/")
    if not args.prefix or any(ch in args.prefix for ch in "*$#?"):
        raise BadInputError(
            "--prefix", f"expected a key prefix such as brdpn/v1, got {args.prefix!r}"
        )
    for ep in args.connect or ():
        proto, sep, addr = ep.partition("/")
        if not (sep and proto and addr):
            raise BadInputError(
                "--connect", f"expected <proto>/<address>, e.g. tcp/127.0.0.1:7447, got {ep!r}"
            )
    if args.zenoh_config and not Path(args.zenoh_config).is_file():
        raise BadInputError("--zenoh-config", f"no such file: {args.zenoh_config}")
    if args.instance_of is not None:
        if args.instance is not None:
            raise BadInputError("--instance-of", "give --instance or --instance-of, not both")
        path = Path(args.instance_of) / "INSTANCE"
        try:
            args.instance = path.read_text().strip()
        except OSError as e:
            raise BadInputError(
                "--instance-of", f"cannot read {path} ({e.strerror}): no service started there"
            ) from None
        if not wire.INSTANCE_ID_RE.fullmatch(args.instance):
            raise BadInputError("--instance-of", f"{path} holds no instance id")
    if args.instance is not None and not wire.INSTANCE_ID_RE.fullmatch(args.instance):
        raise BadInputError("--instance", f"not an instance id: {args.instance!r}")
    sid = getattr(args, "session_id", None)
    if sid is not None and not wire.SESSION_ID_RE.fullmatch(sid):
        raise BadInputError(
            "session_id", f"expected 32 hex digits (the session_id create printed), got {sid!r}"
        )


def _error(code: str, message: str, field: str = "") -> None:
    print(json.dumps({"error": {"code": code, "message": message, "field": field}}))


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``brdpn-client``."""
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = _parser().parse_args(_attach_negative_lists(argv))
    except SystemExit as e:  # --help (0), or a refused option (2, printed as JSON)
        return int(e.code or 0)
    try:
        _check_args(args)
    except BadInputError as e:
        _error("bad_input", e.message, e.field)
        return 2
    if args.connect:
        where = ", ".join(args.connect)
    elif args.zenoh_config:
        where = f"the endpoints of {args.zenoh_config}"
    else:
        where = "tcp/127.0.0.1:7447"
    try:
        client = BrdpnClient(
            connect=args.connect,
            zenoh_config=args.zenoh_config,
            prefix=args.prefix,
            timeout=args.timeout,
        )
    except Exception as e:  # zenoh.open failures (bad config, refused credentials)
        _error("unavailable", f"cannot open a Zenoh session to {where}: {e}")
        return 3
    try:
        with client as c:
            out = run(args, c)
    except ServiceError as e:
        _error(e.code, e.message, e.field)
        return 3 if e.code in ("unavailable", "timeout") else 2
    except BadInputError as e:
        _error("bad_input", e.message, e.field)
        return 2
    except zenoh.ZError as e:
        _error("unavailable", f"zenoh ({where}): {e}")
        return 3
    except KeyboardInterrupt:
        # a predict or plan already sent keeps running on the service until it is done
        _error("interrupted", "interrupted; a query already sent may still run on the service")
        return 130
    except (OSError, ValueError, KeyError, TypeError, IndexError) as e:
        # this side's input, refused while building the request: the service was not asked
        _error("bad_input", f"{type(e).__name__}: {e}")
        return 2
    print(json.dumps(_jsonable(out), indent=1, allow_nan=False))
    if args.cmd == "health" and getattr(out, "status", "") not in ("ok", "degraded"):
        return 1
    if args.cmd == "instances" and not out["instances"]:
        return 1  # as grep: nothing found (scripts can test for a running service)
    if args.cmd in ("plan", "explore") and out["status"] not in ("success", "goal_already_met"):
        return 1  # no push found (no_reachable_candidate, timed_out, planning_failed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
