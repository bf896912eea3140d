"""The bridge and the MCU emulator as real processes (issue 5, "Verified by").

``mwomr-hil node mcu-emulator`` (standalone: its own clock, watchdog 200 ms) and
``mwomr-hil node bridge`` (deadman 80 ms, the default) on a real bus (python-can udp_multicast, or a
pseudo-terminal pair), the test publishing wheel commands over a real Zenoh session:

* deadman: stop publishing commands -> the emulated MCU sees zero voltage (measured, printed);
* kill -9 the bridge (no zero sent) -> the MCU's own watchdog zeroes the motors;
* the bridge publishes the twin's sensor messages (strictly decoded), wheel speeds through
  the profile; SIGINT -> exit 0 after commanding zero.

No timing assertion beyond "became zero" (the machine is shared).
"""

from __future__ import annotations

import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import pytest
import zenoh

from mwomr_hil.msgs.codec import decode, encode, ns_to_time
from mwomr_hil.msgs.types import (AppliedCommand, Imu, NodeStatus, TrialControl, WheelCommand,
                                  WheelEncoders)
from mwomr_hil.nodes.runtime import free_tcp_port

ZERO_RE = re.compile(r"MCU outputs -> zero \(cause=(\w+)\) wall_ns=(\d+) "
                     r"since_last_drive_command_ms=([-\d.na]+)")


class Proc:
    """A node process whose output lines are collected on a thread."""

    def __init__(self, args: list[str]) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.p = subprocess.Popen([sys.executable, "-m", "mwomr_hil.cli", "node", *args],
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env,
                                  stdin=subprocess.DEVNULL)
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        assert self.p.stdout is not None
        for raw in self.p.stdout:
            self.lines.append(raw.decode(errors="replace").rstrip())

    def wait_line(self, pattern: re.Pattern[str] | str, timeout: float) -> re.Match[str]:
        rx = re.compile(pattern) if isinstance(pattern, str) else pattern
        deadline = time.monotonic() + timeout
        seen = 0
        while time.monotonic() < deadline:
            while seen < len(self.lines):
                m = rx.search(self.lines[seen])
                seen += 1
                if m:
                    return m
            if self.p.poll() is not None and seen >= len(self.lines):
                break
            time.sleep(0.01)
        raise AssertionError(f"no line matching {rx.pattern!r}; output:\n" +
                             "\n".join(self.lines[-30:]))

    def stop(self) -> int:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGINT)
            try:
                self.p.wait(10)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(5)
        self._t.join(2)
        return self.p.returncode


class Stack:
    def __init__(self, kind: str, tmp_path) -> None:
        self.z_emu, self.z_bridge = free_tcp_port(), free_tcp_port()
        if kind == "can":
            port = random.Random(time.time_ns()).randrange(40000, 60000)
            self.bus = ["--backend", "can", "--interface", "udp_multicast", "--channel",
                        "239.74.163.2", "--can-option", f"port={port}"]
        else:
            self.link = str(tmp_path / "mcu.pty")
            self.bus = ["--backend", "serial", "--serial-port", self.link]
        self.kind = kind
        self.procs: list[Proc] = []

    def start_emulator(self) -> Proc:
        p = Proc(["mcu-emulator", *self.bus, "--watchdog-ms", "200",
                  "--listen", f"tcp/127.0.0.1:{self.z_emu}", "--no-multicast-scouting"])
        self.procs.append(p)
        p.wait_line("MCU emulator up", 30)
        return p

    def start_bridge(self) -> Proc:
        p = Proc(["bridge", *self.bus, "--deadman-ms", "80",
                  "--listen", f"tcp/127.0.0.1:{self.z_bridge}",
                  "--connect", f"tcp/127.0.0.1:{self.z_emu}", "--no-multicast-scouting"])
        self.procs.append(p)
        p.wait_line("bridge up", 30)
        return p

    def session(self) -> zenoh.Session:
        conf = zenoh.Config()
        conf.insert_json5("connect/endpoints",
                          f'["tcp/127.0.0.1:{self.z_bridge}", "tcp/127.0.0.1:{self.z_emu}"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        return zenoh.open(conf)

    def close(self) -> None:
        for p in reversed(self.procs):
            p.stop()


@pytest.fixture(params=["can", "serial"])
def stack(request, tmp_path) -> Iterator[Stack]:
    s = Stack(request.param, tmp_path)
    try:
        yield s
    finally:
        s.close()


def _drive(session: zenoh.Session, u: list[float], seconds: float) -> int:
    """Publish commands at 100 Hz for ``seconds``; returns the wall time of the last one."""
    pub = session.declare_publisher("mwomr/mwomr0/cmd/wheels")
    last = 0
    end = time.monotonic() + seconds
    i = 0
    while time.monotonic() < end:
        last = time.time_ns()
        pub.put(encode(WheelCommand(timestamp=ns_to_time(last), seq=i, u=u)))
        i += 1
        time.sleep(0.01)
    pub.undeclare()
    return last


def test_deadman_zero_reaches_the_emulated_mcu(stack: Stack) -> None:
    emu = stack.start_emulator()
    stack.start_bridge()
    got: dict[str, list] = {"enc": [], "imu": [], "applied": [], "status": []}
    types = {"enc": WheelEncoders, "imu": Imu, "applied": AppliedCommand, "status": NodeStatus}
    keys = {"enc": "sensors/encoders", "imu": "sensors/imu", "applied": "cmd/applied",
            "status": "status/bridge"}
    with stack.session() as s:
        subs = [s.declare_subscriber(f"mwomr/mwomr0/{keys[k]}",
                                     lambda smp, k=k: got[k].append(
                                         decode(types[k], smp.payload.to_bytes())))
                for k in got]
        time.sleep(1.0)  # discovery
        t_last = _drive(s, [2.0, 2.0, 2.0, 2.0], 1.0)
        m = emu.wait_line(ZERO_RE, 10)
        time.sleep(1.2)  # a status message after the deadman
        for sub in subs:
            sub.undeclare()
    cause, wall_ns, since_ms = m.group(1), int(m.group(2)), m.group(3)
    assert cause == "host_zero"  # the bridge's deadman, not the MCU's own watchdog
    print(f"\n[{stack.kind}] deadman: last command published -> emulated MCU at 0 V: "
          f"{(wall_ns - t_last) / 1e6:.1f} ms (MCU: {since_ms} ms after its last drive "
          f"command; deadman 80 ms)")
    # the bridge published the twin's sensor messages while driving: +2 V on every wheel
    # of paper_robot rolls every wheel forward (profile signs +1)
    assert len(got["enc"]) > 20 and len(got["imu"]) > 20
    assert max(e.omega[0] for e in got["enc"]) > 0.5
    assert all(len(e.ticks) == 4 for e in got["enc"])  # type: ignore[arg-type]
    assert any(a.deadman for a in got["applied"]) and any(a.u == [2.0] * 4
                                                         for a in got["applied"])
    # deadman trips are reported in health: every one in deadman_trips; no trial ran here,
    # so none is a deadline miss (those are the trips while a trial's commands flow)
    trips = got["status"][-1].counters["deadman_trips"]
    assert trips >= 1 and got["status"][-1].deadline_misses == 0
    # the same inside a trial ('start', then commands that stop mid-trial): a deadline miss
    with stack.session() as s:
        st: list[NodeStatus] = []
        sub = s.declare_subscriber("mwomr/mwomr0/status/bridge",
                                   lambda smp: st.append(decode(NodeStatus,
                                                                smp.payload.to_bytes())))
        s.put("mwomr/mwomr0/trial/control", encode(TrialControl(
            timestamp=ns_to_time(time.time_ns()), seq=0, command="start", trial="t",
            epoch_ns=0)))
        time.sleep(0.3)
        _drive(s, [2.0, 2.0, 2.0, 2.0], 0.5)
        emu.wait_line(ZERO_RE, 10)
        time.sleep(1.2)
        sub.undeclare()
    assert st[-1].state == "running", st[-1]
    assert st[-1].counters["deadman_trips"] == trips + 1 and st[-1].deadline_misses == 1
    assert stack.procs[1].stop() == 0  # SIGINT: clean exit
    assert stack.procs[0].stop() == 0


def test_killed_bridge_lets_the_mcu_watchdog_zero(stack: Stack) -> None:
    emu = stack.start_emulator()
    bridge = stack.start_bridge()
    with stack.session() as s:
        time.sleep(1.0)
        stop = threading.Event()

        def keep_driving() -> None:
            pub = s.declare_publisher("mwomr/mwomr0/cmd/wheels")
            i = 0
            while not stop.is_set():
                pub.put(encode(WheelCommand(timestamp=ns_to_time(time.time_ns()), seq=i,
                                            u=[1.5, -1.5, 1.5, -1.5])))
                i += 1
                time.sleep(0.01)
            pub.undeclare()
        t = threading.Thread(target=keep_driving, daemon=True)
        t.start()
        try:
            time.sleep(1.0)
            t_kill = time.time_ns()
            bridge.p.kill()  # SIGKILL: the bridge cannot send zero
            bridge.p.wait(5)
            m = emu.wait_line(ZERO_RE, 10)
        finally:
            stop.set()
            t.join(2)
    cause, wall_ns, since_ms = m.group(1), int(m.group(2)), m.group(3)
    assert cause == "watchdog"
    print(f"\n[{stack.kind}] bridge killed -> MCU watchdog at 0 V after "
          f"{(wall_ns - t_kill) / 1e6:.1f} ms ({since_ms} ms after its last command; "
          f"watchdog 200 ms)")


def test_bad_options_exit_2() -> None:
    p = subprocess.run([sys.executable, "-m", "mwomr_hil.cli", "node", "bridge", "--backend",
                        "serial"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "--serial-port" in p.stderr
    p = subprocess.run([sys.executable, "-m", "mwomr_hil.cli", "node", "bridge", "--profile",
                        "no_such_robot", "--interface", "udp_multicast", "--channel",
                        "239.74.163.2"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "available" in p.stderr
    # values that used to be replaced silently (0 Hz ran at 100 Hz; baud rate 0 was ignored)
    for node, opt, val in [("mcu-emulator", "--sample-rate-hz", "0"),
                           ("mcu-emulator", "--sample-rate-hz", "-5"),
                           ("bridge", "--baudrate", "0")]:
        p = subprocess.run([sys.executable, "-m", "mwomr_hil.cli", "node", node, "--backend",
                            "serial", "--serial-port", "/nonexistent/x.pty", opt, val],
                           capture_output=True, text=True, timeout=60)
        assert p.returncode == 2, p.stderr
        assert re.search(rf"{opt} = {val}(\.0)?: must be a finite number > 0", p.stderr), p.stderr


def _twin_config(tmp_path, via: str):
    from nodes_support import robot_id, write_experiment
    cfg = write_experiment(tmp_path / "exp.yaml", robot=robot_id())
    cfg.write_text(cfg.read_text().replace("  type: twin\n", f"  type: twin\n  via: {via}\n"))
    return cfg


def test_hand_started_twin_behind_the_bridge_stops_cleanly_on_ctrl_c(tmp_path) -> None:
    # Ctrl-C in a terminal signals the whole foreground process group: the twin and (before)
    # its bridge child, which then got a second SIGINT from the twin's close() and printed a
    # KeyboardInterrupt traceback in the middle of closing its Zenoh session
    import tempfile
    cfg = _twin_config(tmp_path, "serial")
    before = {d for d in os.listdir(tempfile.gettempdir()) if d.startswith("mwomr-mcu-")}
    sock = tmp_path / "z.sock"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    p = subprocess.Popen([sys.executable, "-m", "mwomr_hil.cli", "node", "twin", "--config",
                          str(cfg), "--no-multicast-scouting", "--listen",
                          f"unixsock-stream/{sock}"], stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, env=env, start_new_session=True)
    try:
        lines: list[str] = []
        assert p.stdout is not None
        for raw in p.stdout:  # until the bridge child is up
            lines.append(raw.decode(errors="replace"))
            if "bridge up" in lines[-1]:
                break
        assert any("bridge up" in ln for ln in lines), "".join(lines[-30:])
        time.sleep(0.5)
        os.killpg(p.pid, signal.SIGINT)  # what the terminal does
        out = "".join(lines) + p.communicate(timeout=30)[0].decode(errors="replace")
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(5)
    assert p.returncode == 0, out[-3000:]
    assert "Traceback" not in out and "KeyboardInterrupt" not in out, out[-3000:]
    # the pseudo-terminal's temporary directory went with the run
    after = {d for d in os.listdir(tempfile.gettempdir()) if d.startswith("mwomr-mcu-")}
    assert after <= before, after - before


def test_hand_started_twin_takes_bus_options_without_backend(tmp_path) -> None:
    # --profile (any bus option) used to be ignored unless --backend was given too
    cfg = _twin_config(tmp_path, "can")
    r = subprocess.run([sys.executable, "-m", "mwomr_hil.cli", "node", "twin", "--config",
                        str(cfg), "--no-multicast-scouting", "--listen",
                        f"unixsock-stream/{tmp_path / 'z.sock'}", "--profile", "no_such_profile"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stdout[-2000:] + r.stderr[-2000:]
    assert "no_such_profile" in r.stderr


def test_twin_behind_the_bridge_whose_firmware_ended_refuses_the_next_trial() -> None:
    """The MCU emulator's firmware thread ran the trials; once it has ended (an exception,
    logged and faulted), a later trial must fault at 'prepare' with that reason, not report
    ready and stall (no thread would run it). The guard of prepare_trial, on a node object
    whose thread has failed (no bus needed for the check)."""
    from mwomr_hil.experiment.config import load_experiment
    from mwomr_hil.nodes.mcu_emulator_node import McuEmulatorNode
    node = McuEmulatorNode.__new__(McuEmulatorNode)
    node._fw_failed = "MCU emulator loop: RuntimeError: bus gone"
    trial = load_experiment(os.path.join(os.path.dirname(__file__), "..", "experiments",
                                         "ci_smoke.yaml")).trials[0]
    with pytest.raises(RuntimeError, match=r"MCU emulator loop: RuntimeError: bus gone "
                                           r"\(restart this node\)"):
        node.prepare_trial(trial)
