"""A lock-step controller in its own process: adaptive cruise control for one vehicle.

It answers the queries of ``risknet run ... --controller KEY`` (docs/control.md):
each query carries the step's agents (payload) and pairs (attachment) as Arrow IPC;
the reply is one JSON command that sets the vehicle's speed after the next step.

The controller follows its leader at a time gap (a plain ACC: the smaller of a
cruise and a gap-keeping acceleration) and brakes hard when the risk it receives
for its vehicle is high: a 2-D time to collision under ``--ttc-brake`` seconds, or a
``risk_forecast`` over ``--forecast-brake`` (runs with ``--forecast``). Its only
state is the previous command, so the same run seed gives the same commands.

    risknet run highway --duration 30 --listen tcp/127.0.0.1:7460 \\
        --controller risknet/acc --event cut_in:target=eb.3,at=5,reaction_time=0.1
    python examples/controller_acc.py --connect tcp/127.0.0.1:7460 --vehicle eb.3

``--log FILE`` writes one JSON line per step (step, time, speed seen, command,
whether it braked on risk), which the test compares with the stored trajectory.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
import time

import pyarrow as pa
import pyarrow.compute as pc
import zenoh

CRUISE_SPEED = 27.0  # [m/s] set speed
TIME_GAP = 1.5  # [s] to the leader
STANDSTILL_GAP = 5.0  # [m]
MAX_ACCEL = 1.5  # [m/s^2]
COMFORT_DECEL = 3.0  # [m/s^2] most the gap control asks for
RISK_DECEL = 6.0  # [m/s^2] braking on high risk


def acc_accel(speed: float, gap: float | None, leader_speed: float | None) -> float:
    """[m/s^2] the ACC's wish: cruise towards CRUISE_SPEED, or close the gap error."""
    cruise = MAX_ACCEL * (1.0 - (speed / CRUISE_SPEED) ** 4)
    if gap is None or leader_speed is None or not math.isfinite(gap):
        return cruise
    desired = STANDSTILL_GAP + TIME_GAP * speed
    follow = 0.25 * (gap - desired) + 0.6 * (leader_speed - speed)
    return max(-COMFORT_DECEL, min(cruise, follow))


def risk_of(pairs: pa.Table, vehicle: str) -> tuple[float, float]:
    """The vehicle's smallest ttc_2d [s] and largest risk_forecast as ego (NaN-free)."""
    mine = pairs.filter(pc.equal(pc.cast(pairs.column("ego_id"), pa.string()), vehicle))
    ttc = pc.min(mine.column("ttc_2d")).as_py() if mine.num_rows else None
    forecast = pc.max(mine.column("risk_forecast")).as_py() if mine.num_rows else None
    return (ttc if ttc is not None else math.inf), (forecast if forecast is not None else 0.0)


class Acc:
    def __init__(self, vehicle: str, ttc_brake: float, forecast_brake: float, log) -> None:
        self.vehicle, self.ttc_brake, self.forecast_brake = vehicle, ttc_brake, forecast_brake
        self.log = log
        self.last_time: float | None = None

    def command(self, agents: pa.Table, pairs: pa.Table) -> list[dict]:
        ids = pc.cast(agents.column("agent_id"), pa.string())
        rows = agents.filter(pc.equal(ids, self.vehicle)).to_pylist()
        if not rows:
            return []  # not departed yet, or gone: nothing to drive
        me = rows[0]
        time = me["time"]
        dt = 0.1 if self.last_time is None else time - self.last_time
        self.last_time = time
        leader_speed = None
        if me["leader_id"]:
            lead = agents.filter(pc.equal(ids, me["leader_id"])).to_pylist()
            leader_speed = lead[0]["speed"] if lead else None
        accel = acc_accel(me["speed"], me["leader_gap"], leader_speed)
        ttc, forecast = risk_of(pairs, self.vehicle)
        braking = ttc < self.ttc_brake or forecast > self.forecast_brake
        if braking:
            accel = min(accel, -RISK_DECEL)
        speed = max(0.0, me["speed"] + accel * dt)
        if self.log is not None:
            record = {"step": me["step"], "time": time, "speed_seen": me["speed"]}
            record.update(command=speed, braked_on_risk=braking, ttc_2d=min(ttc, 1e9))
            self.log.write(json.dumps(record) + "\n")
            self.log.flush()
        return [{"agent_id": self.vehicle, "speed": speed}]


def serve(session, key: str, acc: Acc) -> None:
    """Answer the run's queries, in order, on this thread (a FIFO channel, not a callback:
    decoding and deciding must not hold Zenoh's threads)."""
    queryable = session.declare_queryable(key)
    print(f"controller_acc: answering {key} for {acc.vehicle}", flush=True)
    while True:
        try:
            query = queryable.recv()
        except zenoh.ZError:  # the session closed: the controller is stopping
            return
        with query:
            try:
                agents = pa.ipc.open_stream(query.payload.to_bytes()).read_all()
                pairs = pa.ipc.open_stream(query.attachment.to_bytes()).read_all()
                commands = acc.command(agents, pairs)
            except Exception as exc:  # tell the run why, rather than let it time out
                query.reply_err(json.dumps({"error": f"{type(exc).__name__}: {exc}"}))
                continue
            query.reply(key, json.dumps(commands), encoding=zenoh.Encoding.APPLICATION_JSON)


def _stop(signum, frame) -> None:
    # raise rather than set an Event: a handler taking the Event's lock could deadlock
    # against a main thread holding it inside wait()
    raise KeyboardInterrupt


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("--key", default="risknet/acc", help="the run's --controller KEYEXPR")
    p.add_argument("--vehicle", required=True, help="the SUMO id of the vehicle to drive")
    p.add_argument("--ttc-brake", type=float, default=2.0, help="[s] brake below this ttc_2d")
    p.add_argument("--forecast-brake", type=float, default=5000.0, help="brake above this")
    p.add_argument("--log", help="JSON lines of the commands, one per step")
    args = p.parse_args(argv)
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("listen/endpoints", json.dumps(args.listen))
    cfg.insert_json5("connect/endpoints", json.dumps(args.connect))
    signal.signal(signal.SIGTERM, _stop)
    log = open(args.log, "w") if args.log else None  # noqa: SIM115 - open for the whole run
    worker = None
    try:
        with zenoh.open(cfg) as session:
            acc = Acc(args.vehicle, args.ttc_brake, args.forecast_brake, log)
            worker = threading.Thread(target=serve, args=(session, args.key, acc), daemon=True)
            worker.start()
            while True:  # until SIGTERM or Ctrl-C
                # Python runs signal handlers in the main thread, and the kernel may hand
                # the signal to one of Zenoh's threads: a wait without timeout never woke
                time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        # the session is closed: the answering thread's recv raises and it returns; a
        # thread still inside Zenoh while Python shut down aborted the process (1 of 20)
        if worker is not None:
            worker.join(timeout=5)
        if log is not None:
            log.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
