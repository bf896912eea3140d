"""Bridge / MCU-emulator settings: from the command line or from a trial's ``plant.bridge``.

Trial YAML (every key optional)::

    plant:
      type: twin
      via: can                      # or serial: the twin runs behind the bridge
      bridge:
        profile: paper_robot        # drivers/profiles/<name>.yaml, or a path
        deadman_s: 0.08             # [s] bridge: zero the motors when commands stop
        watchdog_s: 0.2             # [s] emulated MCU: its own command watchdog
        can: {interface: udp_multicast, channel: 239.74.163.2, port: 43113, bitrate: 500000}
        serial: {port: /tmp/mwomr-mcu.pty, baudrate: 921600}
        can_log: run.blf            # log every CAN frame (python-can BLF/ASC/...)
        can_record: true            # every CAN frame into the trial's MCAP (bridge/can)

Any other key under ``can`` goes to :func:`can.Bus` as is (python-can's configuration). For
CAN across processes on one machine the default is ``udp_multicast`` on a port chosen per run,
so that two runs on one host do not hear each other.
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
from dataclasses import dataclass, field, replace
from typing import Any

from ..hints import did_you_mean as _did_you_mean
from .errors import ProfileError

#: [s] the longest the bridge holds a command stamped for a sample it has not received yet
#: (``BridgeConfig.hold_s``); a deadman must be longer
COMMAND_HOLD_S = 0.02

DEFAULT_MCAST_GROUP = "239.74.163.2"
_TOP = {"profile", "deadman_s", "watchdog_s", "can", "serial", "can_log", "can_record",
        "stamps"}


class SettingsError(ValueError):
    """Invalid bridge settings (names the key and the fix)."""


@dataclass(frozen=True)
class TransportSettings:
    backend: str = "can"  # "can" or "serial"
    can: dict[str, Any] = field(default_factory=dict)  # can.Bus kwargs
    serial_port: str = ""  # device path / pyserial URL (emulator: where to link its pty)
    baudrate: int = 921600
    can_log: str | None = None  # BLF / ASC / ... file of every CAN frame
    can_record: bool = False  # publish every CAN frame on bridge/can (the trial's MCAP)
    profile: str = "paper_robot"
    deadman_s: float = 0.08  # [s]
    watchdog_s: float = 0.2  # [s]
    stamps: str = "host"  # bridge stamp mode: host, or mcu (epoch + MCU clock)

    def backend_kwargs(self, device_side: bool = False) -> dict[str, Any]:
        """Keyword arguments of :func:`mwomr_hil.bridge.backend.open_backend`."""
        if self.backend == "can":
            kw = dict(self.can)
            if not device_side and self.can_log:
                kw["log_file"] = self.can_log
            return kw
        if not self.serial_port:
            raise SettingsError("serial backend: no port given (--serial-port PATH, or "
                                "plant.bridge.serial.port)")
        kw = {"port": self.serial_port, "baudrate": self.baudrate}
        if device_side:
            kw["create_pty"] = True
        return kw

    def to_args(self) -> list[str]:
        """The same settings as ``mwomr-hil node bridge`` arguments."""
        out = ["--backend", self.backend, "--profile", self.profile,
               "--deadman-ms", repr(self.deadman_s * 1e3), "--stamps", self.stamps]
        if self.backend == "can":
            c = dict(self.can)
            for k, flag in (("interface", "--interface"), ("channel", "--channel"),
                            ("bitrate", "--bitrate")):
                if c.get(k) is not None:
                    out += [flag, str(c.pop(k))]
            for k, v in c.items():
                out += ["--can-option", f"{k}={v}"]
            if self.can_log:
                out += ["--can-log", self.can_log]
            if self.can_record:
                out += ["--can-record"]
        else:
            out += ["--serial-port", self.serial_port, "--baudrate", str(self.baudrate)]
        return out

    def resolved_for_run(self) -> "TransportSettings":
        """Fill what a managed run must choose itself: a udp_multicast port of its own, a
        pseudo-terminal path in a fresh temporary directory."""
        if self.backend == "can":
            c = dict(self.can)
            c.setdefault("interface", "udp_multicast")
            if c["interface"] == "udp_multicast":
                c.setdefault("channel", DEFAULT_MCAST_GROUP)
                c.setdefault("port", 40000 + (os.getpid() * 7919) % 20000)
            return replace(self, can=c)
        if not self.serial_port:
            d = tempfile.mkdtemp(prefix="mwomr-mcu-")
            return replace(self, serial_port=os.path.join(d, "mcu.pty"))
        return self


def _num(where: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
        raise SettingsError(f"{where} = {v!r}: must be a finite number > 0")
    return float(v)


def _scalar(v: str) -> Any:
    for conv in (int, float):
        try:
            return conv(v)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(v.lower(), v)


def from_plant(via: str, bridge: dict[str, Any] | None, where: str = "plant.bridge"
               ) -> TransportSettings:
    """Settings of a trial with ``plant.via`` = ``can`` or ``serial``."""
    if via not in ("can", "serial"):
        raise SettingsError(f"plant.via = {via!r}: the bridge runs for 'can' or 'serial'")
    b = dict(bridge or {})
    unknown = sorted(set(b) - _TOP)
    if unknown:
        raise SettingsError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(_TOP)}")
    can = b.get("can", {}) or {}
    ser = b.get("serial", {}) or {}
    if not isinstance(can, dict) or not isinstance(ser, dict):
        raise SettingsError(f"{where}.can and {where}.serial must be mappings")
    unknown = sorted(set(ser) - {"port", "baudrate"})
    if unknown:
        raise SettingsError(f"{where}.serial: unknown key(s) {unknown}; allowed: port, baudrate")
    stamps = b.get("stamps", "mcu")  # the emulator's MCU clock is the trial's clock
    if stamps not in ("host", "mcu"):
        raise SettingsError(f"{where}.stamps = {stamps!r}: host or mcu")
    record = b.get("can_record", False)
    if not isinstance(record, bool):
        raise SettingsError(f"{where}.can_record = {record!r}: true or false")
    if record and via != "can":
        raise SettingsError(f"{where}.can_record: records CAN frames, and plant.via is "
                            f"{via!r} (the serial link has none): remove it or use via: can")
    return TransportSettings(
        backend=via, can=dict(can), serial_port=str(ser.get("port", "")),
        baudrate=int(_num(f"{where}.serial.baudrate", ser.get("baudrate", 921600))),
        can_log=b.get("can_log"), can_record=record,
        profile=str(b.get("profile", "paper_robot")),
        deadman_s=_num(f"{where}.deadman_s", b.get("deadman_s", TransportSettings.deadman_s)),
        watchdog_s=_num(f"{where}.watchdog_s", b.get("watchdog_s", 0.2)), stamps=stamps)


_SERIAL_KEYS = ("port", "baudrate")


def _typed(at: str, v: Any, kind: str) -> list[str]:
    """[] if ``v`` is a ``kind`` (str, bool, positive, count, channel, ip_port), else its
    error."""
    ok = {"str": isinstance(v, str), "bool": isinstance(v, bool),
          "positive": not isinstance(v, bool) and isinstance(v, (int, float))
          and math.isfinite(v) and v > 0,
          "count": type(v) is int and v > 0,
          "channel": isinstance(v, str) or type(v) is int,
          "ip_port": type(v) is int and 0 < v < 65536}[kind]
    what = {"str": "a string", "bool": "true or false", "positive": "a finite number > 0",
            "count": "an integer > 0", "channel": "a string or an integer (can0, 0, ...)",
            "ip_port": "an integer 1..65535"}[kind]
    return [] if ok else [f"{at}: expected {what}, got {v!r}"]


def _unknown(keys: Any, allowed: Any, at: str) -> list[str]:
    return [f"{at}.{k}: unknown key{_did_you_mean(k, allowed)}; allowed: "
            f"{', '.join(sorted(allowed))}" for k in keys if k not in allowed]


def _can_names(at: str, interface: Any, can_log: Any) -> list[str]:
    """python-can's own names: its interfaces and the log formats it writes (by suffix)."""
    errs: list[str] = []
    if isinstance(interface, str):
        from can.interfaces import VALID_INTERFACES
        if interface not in VALID_INTERFACES:
            errs.append(f"{at}.can.interface: python-can has no interface {interface!r}"
                        f"{_did_you_mean(interface, VALID_INTERFACES)}; choose one of "
                        f"{', '.join(sorted(VALID_INTERFACES))}")
    if isinstance(can_log, str):
        from can.io import logger
        getattr(logger, "_update_writer_plugins", lambda: None)()  # plug-in formats
        parts = [x.lower() for x in os.path.basename(can_log).split(".")[1:]]
        if parts[-1:] == ["gz"]:
            parts.pop()
        if not parts or f".{parts[-1]}" not in logger.MESSAGE_WRITERS:
            errs.append(f"{at}.can_log: python-can cannot write {can_log!r}; name a file ending "
                        f"in {', '.join(sorted(logger.MESSAGE_WRITERS))} (optionally + .gz)")
    return errs


def plant_bridge_errors(bridge: Any, where: str = "plant.bridge") -> list[str]:
    """Every problem of a trial's ``plant.bridge`` mapping, one ``key.path: what`` each (empty
    when valid): the load-time check of ``mwomr-hil check`` / ``run``
    (:mod:`mwomr_hil.experiment.config` adds each key's YAML line). Beyond what
    :func:`from_plant` checks (it stops at the first problem): the types of ``profile``,
    ``can_log``, ``can_record``, ``serial.port`` and of the well-known ``can`` keys, that the
    driver profile loads, that python-can has ``can.interface`` and writes ``can_log``'s
    format."""
    if bridge is None:
        return []
    if not isinstance(bridge, dict):
        return [f"{where}: expected a mapping, got {bridge!r}"]
    errs = _unknown(bridge, _TOP, where)
    kinds = {"profile": "str", "can_log": "str", "can_record": "bool", "deadman_s": "positive",
             "watchdog_s": "positive"}
    for k, kind in kinds.items():
        errs += _typed(f"{where}.{k}", bridge[k], kind) if k in bridge else []
    dm = bridge.get("deadman_s")
    if not _typed(f"{where}.deadman_s", dm, "positive") and dm is not None \
            and dm <= COMMAND_HOLD_S:
        errs.append(f"{where}.deadman_s: {dm!r} s must be longer than the bridge's "
                    f"{COMMAND_HOLD_S * 1e3:g} ms command hold (a command stamped for a "
                    "sample not yet received waits at most that long); e.g. 0.08")
    if "stamps" in bridge and bridge["stamps"] not in ("host", "mcu"):
        errs.append(f"{where}.stamps: expected host or mcu, got {bridge['stamps']!r}")
    if isinstance(bridge.get("profile"), str):
        from .profiles import load_profile
        try:
            load_profile(bridge["profile"])
        except ProfileError as exc:
            errs.append(f"{where}.profile: {exc}")
    sub: dict[str, dict[str, Any]] = {}
    for k in ("can", "serial"):
        v = bridge.get(k)
        sub[k] = v if isinstance(v, dict) else {}
        if v is not None and not isinstance(v, dict):
            errs.append(f"{where}.{k}: expected a mapping, got {v!r}")
    errs += _unknown(sub["serial"], _SERIAL_KEYS, f"{where}.serial")
    for sec, k, kind in (("serial", "port", "str"), ("serial", "baudrate", "count"),
                         ("can", "interface", "str"), ("can", "channel", "channel"),
                         ("can", "bitrate", "count"), ("can", "port", "ip_port")):
        if sub[sec].get(k) is not None:
            errs += _typed(f"{where}.{sec}.{k}", sub[sec][k], kind)
    return errs + _can_names(where, sub["can"].get("interface"), bridge.get("can_log"))


def plant_settings(trials: dict[str, Any]) -> TransportSettings | None:
    """The bridge settings shared by a node's trials, or None if they run the twin directly.

    Raises :class:`SettingsError` when the trials mix ``via`` values or bridge settings (one
    process holds one bus: give such trials different robot ids).
    """
    seen: dict[str, tuple[str, Any]] = {}
    for name, t in trials.items():
        seen[name] = (t.plant.via, t.plant.bridge)
    vias = {v for v, _ in seen.values()}
    if not vias or vias == {"direct"}:
        return None
    if len(vias) > 1 or len({repr(b) for _, b in seen.values()}) > 1:
        raise SettingsError(
            "trials served by one plant node must share plant.via and plant.bridge (one bus "
            f"per process); got {', '.join(f'{n}: via {v}' for n, (v, _) in sorted(seen.items()))}"
            "; give them different robot ids")
    via, bridge = next(iter(seen.values()))
    return from_plant(via, bridge)


def add_transport_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``mwomr-hil node bridge`` and ``mwomr-hil node mcu-emulator``."""
    g = parser.add_argument_group("motor-driver bus (bridge, mcu-emulator)")
    g.add_argument("--backend", choices=("can", "serial"), default=None,
                   help="transport to the MCU (default: the trial's plant.via, else can)")
    g.add_argument("--interface", default=None,
                   help="python-can interface: socketcan, slcan, pcan, kvaser, gs_usb, "
                        "udp_multicast, ... (default: python-can's configuration)")
    g.add_argument("--channel", default=None, help="python-can channel (can0, COM4, ...)")
    g.add_argument("--bitrate", type=int, default=None, help="CAN bitrate [bit/s]")
    g.add_argument("--can-option", action="append", default=[], metavar="KEY=VALUE",
                   help="any other can.Bus keyword (e.g. port=43113 for udp_multicast)")
    g.add_argument("--can-log", default=None, metavar="FILE",
                   help="log every CAN frame with python-can (.blf, .asc, .log, .csv)")
    g.add_argument("--can-record", action="store_true", default=None,
                   help="bridge: publish every CAN frame sent and received on "
                        "mwomr/<robot>/bridge/can, in batches every 50 ms (the trial's MCAP "
                        "records it; CAN only)")
    g.add_argument("--serial-port", default=None, metavar="PATH",
                   help="serial device or pyserial URL (mcu-emulator: where to create its "
                        "pseudo-terminal)")
    g.add_argument("--baudrate", type=int, default=None,
                   help="motor-board serial baud rate (921600; node lidar: 115200)")
    g.add_argument("--profile", default=None, metavar="NAME|FILE",
                   help="driver profile (drivers/profiles/NAME.yaml; default paper_robot)")
    g.add_argument("--deadman-ms", type=float, default=None,
                   help="bridge: zero the motors when commands stop for this long (80)")
    g.add_argument("--watchdog-ms", type=float, default=None,
                   help="mcu-emulator: its own command watchdog (200)")
    g.add_argument("--stamps", choices=("host", "mcu"), default=None,
                   help="bridge: sensor stamps on the host clock (default; the MCU clock "
                        "mapped by the lowest delay) or epoch + MCU clock (an emulator "
                        "whose clock is the trial's)")
    g.add_argument("--sample-rate-hz", type=float, default=100.0,
                   help="mcu-emulator without a trial: sample rate [Hz]")
    g.add_argument("--name", default=None, help="node name (default: bridge / mcu-emulator)")


def from_args(args: argparse.Namespace, base: TransportSettings | None = None
              ) -> TransportSettings:
    """Command-line settings, on top of ``base`` (a trial's) where given."""
    s = base or TransportSettings()
    can = dict(s.can)
    for k in ("interface", "channel", "bitrate"):
        v = getattr(args, k, None)
        if v is not None:
            can[k] = v
    for kv in getattr(args, "can_option", []) or []:
        k, sep, v = kv.partition("=")
        if not sep or not k:
            raise SettingsError(f"--can-option {kv!r}: expected KEY=VALUE (e.g. port=43113)")
        can[k] = _scalar(v)
    upd: dict[str, Any] = {"can": can}
    if getattr(args, "backend", None):
        upd["backend"] = args.backend
    if getattr(args, "serial_port", None):
        upd["serial_port"] = args.serial_port
    if getattr(args, "baudrate", None) is not None:
        upd["baudrate"] = int(_num("--baudrate", args.baudrate))
    if getattr(args, "can_log", None):
        upd["can_log"] = args.can_log
    if getattr(args, "can_record", None):
        upd["can_record"] = True
    if getattr(args, "profile", None):
        upd["profile"] = args.profile
    if getattr(args, "deadman_ms", None) is not None:
        upd["deadman_s"] = _num("--deadman-ms", args.deadman_ms) / 1e3
        if upd["deadman_s"] <= COMMAND_HOLD_S:
            raise SettingsError(f"--deadman-ms {args.deadman_ms:g}: must be longer than the "
                                f"bridge's {COMMAND_HOLD_S * 1e3:g} ms command hold "
                                "(default 80)")
    if getattr(args, "watchdog_ms", None) is not None:
        upd["watchdog_s"] = _num("--watchdog-ms", args.watchdog_ms) / 1e3
    if getattr(args, "stamps", None):
        upd["stamps"] = args.stamps
    try:
        return replace(s, **upd)
    except ProfileError as exc:  # pragma: no cover - profiles load later
        raise SettingsError(str(exc)) from exc
