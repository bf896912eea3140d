"""One place that turns a node's command line into a Zenoh 1.x session configuration.

Every process (nodes, manager, ``run``) takes ``--mode``, ``--connect``, ``--listen`` and
``--zenoh-config`` (like the zenoh-python examples), plus optionally a TLS identity and the
access-control policy; :func:`build_config` merges them, in this order (later wins):

1. the JSON5 file given by ``--zenoh-config`` (e.g. one of ``deploy/zenoh/*.json5``), or
   Zenoh's defaults;
2. scouting: multicast off unless the file says otherwise (lab networks often block it;
   ``connect``/``listen`` endpoints and gossip over them are what the layouts rely on);
3. ``mode``, ``connect``, ``listen`` when given (replacing the file's lists);
4. ``tls``: the identity's CA, certificate and key for both listening and connecting,
   ``enable_mtls`` (mutual authentication) and only the ``tls`` link protocol;
5. ``acl``: the ``access_control`` block of :mod:`mwomr_hil.security.acl`.

It then checks the result: with TLS on, every endpoint must be ``tls/...`` (a ``tcp/``
link carries no certificate, so the ACL would silently deny everything on it).

Zenoh keys used (zenoh-config 1.10, checked against the installed eclipse-zenoh 1.10.2):
``transport/link/tls/{root_ca_certificate, listen_private_key, listen_certificate,
enable_mtls, connect_private_key, connect_certificate, verify_name_on_connect}``,
``transport/link/protocols``, ``scouting/multicast/enabled``, ``access_control``.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .acl import AclPolicy, acl_block
from .certs import CertError, Identity, load_identity

if TYPE_CHECKING:  # zenoh is imported only by build_config, so the dict form stays I/O-free
    import zenoh

__all__ = [
    "ZenohConfigError",
    "MODES",
    "build_config",
    "build_config_dict",
    "config_endpoints",
    "config_overrides",
    "add_security_arguments",
    "security_from_args",
    "write_json5",
]

MODES = ("peer", "client", "router")
#: link protocols zenoh-python 1.10.2 is built with that an endpoint may name
PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial", "vsock")

#: Zenoh's default listen endpoints when the configuration sets none (zenoh-config 1.10).
_ZENOH_DEFAULT_LISTEN = {"router": ["tcp/[::]:7447"], "peer": ["tcp/[::]:0"]}


class ZenohConfigError(ValueError):
    """A Zenoh configuration is invalid (the message names the option and the fix)."""


def _check_endpoint(ep: str, option: str) -> str:
    proto, sep, rest = ep.partition("/")
    if not sep or not rest or proto not in PROTOCOLS:
        raise ZenohConfigError(
            f"{option} {ep!r}: an endpoint is PROTOCOL/ADDRESS:PORT with PROTOCOL one of "
            f"{', '.join(PROTOCOLS)} (e.g. tcp/10.0.0.1:7447, tls/10.0.0.1:7447)")
    return ep


def config_overrides(mode: str | None = None, connect: Sequence[str] = (),
                     listen: Sequence[str] = (), *, tls: Identity | None = None,
                     mtls: bool = True, acl: AclPolicy | bool | None = None,
                     multicast_scouting: bool | None = False,
                     verify_name_on_connect: bool | None = None,
                     check_files: bool = True) -> list[tuple[str, Any]]:
    """The ``(path, value)`` settings the arguments stand for, in the order they apply.

    ``path`` is a Zenoh configuration path (``transport/link/tls/enable_mtls``); values are
    JSON-serialisable. Empty ``connect`` / ``listen`` and ``None`` leave the base alone.
    ``check_files=False`` accepts certificate paths that exist only on the target host.
    """
    out: list[tuple[str, Any]] = []
    if mode is not None:
        if mode not in MODES:
            raise ZenohConfigError(f"--mode {mode!r}: expected one of {', '.join(MODES)}")
        out.append(("mode", mode))
    if multicast_scouting is not None:
        out.append(("scouting/multicast/enabled", bool(multicast_scouting)))
    if connect:
        out.append(("connect/endpoints", [_check_endpoint(e, "--connect") for e in connect]))
    if listen:
        out.append(("listen/endpoints", [_check_endpoint(e, "--listen") for e in listen]))
    if tls is not None:
        if check_files:
            for p in (tls.ca, tls.cert, tls.key):
                if not Path(p).is_file():
                    raise ZenohConfigError(f"TLS identity {tls.name!r}: {p} not found (issue it "
                                           "with 'mwomr-hil certs issue ...')")
            ca, cert, key = (str(Path(p).resolve()) for p in (tls.ca, tls.cert, tls.key))
        else:
            ca, cert, key = (str(p) for p in (tls.ca, tls.cert, tls.key))
        out += [
            ("transport/link/protocols", ["tls"]),
            ("transport/link/tls/root_ca_certificate", ca),
            ("transport/link/tls/listen_certificate", cert),
            ("transport/link/tls/listen_private_key", key),
            ("transport/link/tls/connect_certificate", cert),
            ("transport/link/tls/connect_private_key", key),
            ("transport/link/tls/enable_mtls", bool(mtls)),
        ]
        if verify_name_on_connect is not None:
            out.append(("transport/link/tls/verify_name_on_connect", bool(verify_name_on_connect)))
    block = acl_block(acl)
    if block is not None:
        if tls is None:
            raise ZenohConfigError(
                "access control matches peers by their certificate's common name, so it needs "
                "a TLS identity: give tls=Identity (--tls-dir DIR --tls-name ROLE)")
        out.append(("access_control", block))
    return out


def _set_path(d: dict[str, Any], path: str, value: Any) -> None:
    *parents, leaf = path.split("/")
    for p in parents:
        d = d.setdefault(p, {})
    d[leaf] = copy.deepcopy(value)


def _endpoints_for(value: Any, mode: str) -> list[str]:
    if isinstance(value, dict):  # mode-dependent value
        return list(value.get(mode, []) or [])
    return list(value or [])


def _finish(get: Any, put: Any, tls_on: bool, mode: str) -> None:
    """Replace Zenoh's tcp default listener by tls when TLS is on; reject non-TLS links."""
    if not tls_on:
        return
    listen = get("listen/endpoints")
    if listen == _ZENOH_DEFAULT_LISTEN:
        put("listen/endpoints", [] if mode == "client"
            else [e.replace("tcp/", "tls/", 1) for e in _ZENOH_DEFAULT_LISTEN[mode]])
    for option, path in (("--connect", "connect/endpoints"), ("--listen", "listen/endpoints")):
        for ep in _endpoints_for(get(path), mode):
            if not str(ep).startswith("tls/"):
                raise ZenohConfigError(
                    f"{option} endpoint {ep!r} is not TLS while a TLS identity is configured: "
                    f"use tls/{str(ep).partition('/')[2]} (and give the peer's address that "
                    "its certificate names)")


def build_config_dict(mode: str = "peer", connect: Sequence[str] = (),
                      listen: Sequence[str] = (), *, tls: Identity | None = None,
                      mtls: bool = True, acl: AclPolicy | bool | None = None,
                      multicast_scouting: bool = False, gossip: bool = True,
                      verify_name_on_connect: bool | None = None,
                      check_files: bool = True) -> dict[str, Any]:
    """A complete configuration as a JSON-serialisable dict (JSON is valid JSON5).

    Same arguments as :func:`build_config` without a base file; imports no zenoh. Used to
    write ``deploy/zenoh/*.json5`` and by tests.
    """
    d: dict[str, Any] = {"mode": mode, "connect": {"endpoints": []},
                         "scouting": {"multicast": {"enabled": False}}}
    if not gossip:  # Zenoh's default is on: peers find each other over the links they have
        d["scouting"]["gossip"] = {"enabled": False}
    for path, value in config_overrides(mode, connect, listen, tls=tls, mtls=mtls, acl=acl,
                                        multicast_scouting=multicast_scouting,
                                        verify_name_on_connect=verify_name_on_connect,
                                        check_files=check_files):
        _set_path(d, path, value)

    def get(path: str) -> Any:
        node: Any = d
        for p in path.split("/"):
            if not isinstance(node, dict) or p not in node:
                return _ZENOH_DEFAULT_LISTEN if path == "listen/endpoints" else None
            node = node[p]
        return node

    _finish(get, lambda p, v: _set_path(d, p, v), tls is not None, mode)
    return d


def build_config(mode: str | None = None, connect: Sequence[str] = (),
                 listen: Sequence[str] = (),
                 zenoh_config_path: str | os.PathLike[str] | None = None, *,
                 tls: Identity | None = None, mtls: bool = True,
                 acl: AclPolicy | bool | None = None,
                 multicast_scouting: bool | None = None,
                 verify_name_on_connect: bool | None = None,
                 default_multicast: bool = False) -> "zenoh.Config":
    """Build the ``zenoh.Config`` of one process from its command-line options.

    Parameters
    ----------
    mode
        ``peer``, ``client`` or ``router``; None: the file's mode (Zenoh's default: peer).
    connect, listen
        Endpoints (``tcp/10.0.0.1:7447``, ``tls/pc.local:7447``); when non-empty they replace
        the file's lists.
    zenoh_config_path
        A Zenoh JSON5 file (``--zenoh-config``), e.g. ``deploy/zenoh/jetson-client.json5``.
    tls
        TLS identity (:func:`mwomr_hil.security.certs.load_identity`); None: the file's TLS
        settings, if any.
    mtls
        With ``tls``: require and present client certificates (mutual TLS).
    acl
        True: the default :class:`~mwomr_hil.security.acl.AclPolicy`; an ``AclPolicy``; None
        or False: the file's ``access_control`` (none by default). Needs ``tls``.
    multicast_scouting
        None: ``default_multicast``, unless the file sets it; True/False: force.
    verify_name_on_connect
        None: Zenoh's default (verify the dialled address against the peer's SANs).
    default_multicast
        What ``multicast_scouting=None`` means when the file does not say either: False (off,
        the layouts' choice) or True (Zenoh's own default, kept by the nodes' command line
        for compatibility: ``--no-multicast-scouting`` turns it off).

    Returns
    -------
    zenoh.Config
        Ready for ``with zenoh.open(config) as session:``.

    Raises
    ------
    ZenohConfigError
        Bad mode or endpoint, missing certificate file, ACL without TLS, a non-TLS endpoint
        with TLS on, or a file Zenoh rejects (the message says which and why).
    """
    import zenoh

    if zenoh_config_path is not None:
        path = Path(zenoh_config_path)
        if not path.is_file():
            raise ZenohConfigError(f"--zenoh-config {path}: no such file")
        try:
            conf = zenoh.Config.from_file(str(path))
        except zenoh.ZError as exc:
            raise ZenohConfigError(f"--zenoh-config {path}: Zenoh rejects it: {exc}") from exc
    else:
        conf = zenoh.Config()
    file_multicast = json.loads(conf.get_json("scouting/multicast/enabled"))
    if multicast_scouting is None and file_multicast is None:
        multicast_scouting = default_multicast  # the file does not say
    for key, value in config_overrides(mode, connect, listen, tls=tls, mtls=mtls, acl=acl,
                                       multicast_scouting=multicast_scouting,
                                       verify_name_on_connect=verify_name_on_connect):
        try:
            conf.insert_json5(key, json.dumps(value))
        except zenoh.ZError as exc:
            raise ZenohConfigError(f"Zenoh rejects {key} = {json.dumps(value)[:200]}: "
                                   f"{exc}") from exc

    def get(p: str) -> Any:
        return json.loads(conf.get_json(p))

    def put(p: str, v: Any) -> None:
        conf.insert_json5(p, json.dumps(v))

    eff_mode = get("mode") or "peer"
    _finish(get, put, tls is not None or _tls_configured(get), eff_mode)
    return conf


def _tls_configured(get: Any) -> bool:
    return bool(get("transport/link/tls/connect_certificate")
                or get("transport/link/tls/listen_certificate"))


def config_endpoints(conf: "zenoh.Config") -> tuple[str, list[str], list[str], bool]:
    """``(mode, listen, connect, tls)`` of a configuration (e.g. from :func:`build_config`):
    the effective mode, its listen and connect endpoints (mode-dependent lists resolved for
    that mode; Zenoh's defaults where nothing is set) and whether a TLS certificate is set."""
    def get(p: str) -> Any:
        return json.loads(conf.get_json(p))

    mode = get("mode") or "peer"
    return (mode, [str(e) for e in _endpoints_for(get("listen/endpoints"), mode)],
            [str(e) for e in _endpoints_for(get("connect/endpoints"), mode)],
            _tls_configured(get))


def write_json5(config: dict[str, Any], path: str | os.PathLike[str], *,
                header: str = "") -> Path:
    """Write ``config`` as a JSON5 file (JSON with a ``//`` comment header)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    lines = [f"// {line}".rstrip() for line in header.strip().splitlines()] if header else []
    p.write_text("\n".join([*lines, json.dumps(config, indent=2)]) + "\n")
    return p


# -- shared command-line options ------------------------------------------------------------

def add_security_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--tls-dir``, ``--tls-name``, ``--no-mtls`` and ``--acl`` to a node's parser."""
    g = parser.add_argument_group("security (see docs/deployment.md)")
    g.add_argument("--tls-dir", metavar="DIR", default=None,
                   help="directory with NAME.crt, NAME.key and ca.crt "
                        "(from 'mwomr-hil certs issue'); enables TLS on every link")
    g.add_argument("--tls-name", metavar="NAME", default=None,
                   help="identity (certificate CN) to use from --tls-dir, e.g. controller")
    g.add_argument("--no-mtls", action="store_true",
                   help="TLS without client certificates (no access control possible)")
    g.add_argument("--acl", action="store_true",
                   help="enforce the access-control policy (needs --tls-dir/--tls-name)")


def security_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """``{"tls": Identity | None, "mtls": bool, "acl": bool}`` for :func:`build_config`.

    Raises
    ------
    ZenohConfigError
        Only one of ``--tls-dir`` / ``--tls-name``, or a missing file.
    """
    tls_dir = getattr(args, "tls_dir", None)
    tls_name = getattr(args, "tls_name", None)
    if (tls_dir is None) != (tls_name is None):
        raise ZenohConfigError("--tls-dir and --tls-name go together: give both "
                               "(e.g. --tls-dir certs/jetson --tls-name controller)")
    ident = None
    if tls_dir is not None:
        try:
            ident = load_identity(tls_dir, tls_name)
        except CertError as exc:
            raise ZenohConfigError(str(exc)) from exc
    return {"tls": ident, "mtls": not getattr(args, "no_mtls", False),
            "acl": bool(getattr(args, "acl", False))}
