"""``cvpp-sitl replay LOG.mcap``: re-send a flight's telemetry, or re-run it (``--resimulate``).

The work is done by :mod:`cvpp_sitl.logs.replay`. Exit codes: 0 (replayed; or resimulation
identical), 1 (resimulation diverges), 2 (bad input: one line on stderr).
"""

from __future__ import annotations

from . import UsageError, finite_float


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "replay",
        help="re-send a flight log's telemetry to ground stations, or re-run its simulation",
        description="Re-send the telemetry of a `cvpp-sitl run` flight log over MAVLink links "
        "at the recorded pace (or --speedup X), so a ground station can watch a past flight; or, "
        "with --resimulate, re-run the simulation from the recorded inputs and compare the state "
        "with the log byte for byte (exit 0 identical, 1 diverges, 2 bad input).",
    )
    p.add_argument("log", metavar="LOG.mcap",
                   help="flight log written by `cvpp-sitl run` (or, with --resimulate, `fly`)")
    p.add_argument(
        "--link",
        action="append",
        metavar="URL",
        help="udpout:HOST:PORT, udpin:HOST:PORT or tcpin:HOST:PORT (repeatable; "
        "default: udpout:127.0.0.1:14550 and udpout:127.0.0.1:14540)",
    )
    p.add_argument(
        "--speedup",
        type=finite_float,
        default=1.0,
        help="recorded simulated seconds per wall second; 0 = as fast as possible (default 1)",
    )
    p.add_argument(
        "--all-links",
        action="store_true",
        help="also replay the replies the vehicle sent to single clients (PARAM_VALUE, "
        "COMMAND_ACK, mission items); default: only what went to every link",
    )
    p.add_argument(
        "--keep-seq",
        action="store_true",
        help="send the recorded bytes untouched (default: fresh contiguous sequence "
        "numbers, so clients see no loss from skipped replies and repeated "
        "heartbeats)",
    )
    p.add_argument(
        "--resimulate",
        action="store_true",
        help="re-run the simulation from the recorded inputs (no sockets) and compare "
        "/plant/state with the log byte for byte",
    )
    p.add_argument(
        "--topic",
        action="append",
        metavar="NAME",
        help="with --resimulate: compare this topic too (repeatable), e.g. "
        "/controller/output; 'state' = every deterministic state topic",
    )
    p.add_argument(
        "--out",
        metavar="PATH",
        help="with --resimulate: keep the resimulated log here (default: deleted)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=replay)


def replay(args) -> int:
    from cvpp_sitl.logs import replay as rp
    from cvpp_sitl.logs.logtools import LogError

    if args.resimulate:
        if args.link or args.all_links or args.keep_seq:
            raise UsageError(
                "--link, --all-links and --keep-seq are for the telemetry replay, not --resimulate"
            )
        topics = ["/plant/state"]
        for t in args.topic or []:
            for name in rp.STATE_TOPICS if t == "state" else (t,):
                if name not in topics:
                    topics.append(name)
        try:
            if rp.log_kind(args.log) == "fly":
                from cvpp_sitl.apps.flight import resimulate_fly

                result = resimulate_fly(args.log, topics=topics, out_path=args.out)
            else:
                result = rp.resimulate(args.log, topics=topics, out_path=args.out)
        except LogError as err:
            raise UsageError(str(err)) from None
        print(rp.format_json(result.to_dict()) if args.json else result.describe(), flush=True)
        return 0 if result.identical else 1
    if args.topic or args.out:
        raise UsageError("--topic and --out go with --resimulate")
    return _telemetry(args, rp, LogError)


def _telemetry(args, rp, log_error) -> int:
    from cvpp_sitl.sim.runtime import DEFAULT_LINKS
    from cvpp_sitl.sim.transport import parse_url

    links = tuple(args.link) if args.link else DEFAULT_LINKS
    for url in links:
        parse_url(url)  # ValueError with a sentence for a bad URL
    try:  # two streaming passes: the count and span first, then the frames as they go out
        count, first_us, last_us = rp.outbound_summary(args.log, include_replies=args.all_links)
    except log_error as err:
        raise UsageError(str(err)) from None
    messages = rp.iter_outbound(args.log, include_replies=args.all_links)
    player = rp.TelemetryReplay(messages, links, args.speedup, resequence=not args.keep_seq)
    try:
        player.open()
    except OSError as err:
        raise UsageError(str(err)) from None
    span_s = (last_us - first_us) * 1e-6
    if not args.json:
        print(
            f"replaying {count} messages ({span_s:.1f} s simulated) of {args.log} at "
            f"{'full speed' if args.speedup == 0 else f'{args.speedup:g}x'} on "
            + ", ".join(player.bound_links()),
            flush=True,
        )
        for url in player.bound_links():
            kind, host, port = url.split(":")
            if kind == "udpout":
                print(
                    f"  {url}: QGroundControl listens here by default on UDP {port}; "
                    f"pymavlink: mavutil.mavlink_connection('udpin:{host}:{port}')",
                    flush=True,
                )
    stats = player.run()
    if args.json:
        print(
            rp.format_json(
                {
                    "log": str(args.log),
                    "links": player.links,
                    "speedup": args.speedup,
                    **stats.to_dict(),
                }
            ),
            flush=True,
        )
    else:
        how = "stopped" if stats.stopped else "done"
        print(
            f"{how}: sent {stats.sent} frames up to {stats.end_s:.1f} s simulated "
            f"({stats.heartbeats_added} repeated heartbeats, {stats.datagrams_ignored} client "
            "datagrams ignored)",
            flush=True,
        )
    return 0
