"""The twin behind the bridge on a secured network (issues 5 and 6 together).

With ``plant: {type: twin, via: can|serial}`` the twin node (``run_as_twin`` in
mwomr_hil/nodes/mcu_emulator_node.py) starts a bridge process of its own. Under ``run --tls-dir
... --acl`` that child must join the mutual-TLS mesh and be allowed to put what it publishes
(sensors/encoders, sensors/imu, cmd/applied, clock, status/bridge): it runs under the *twin's*
identity (same --tls-dir / --tls-name / --no-mtls / --acl / --zenoh-config), which the access-
control policy already gives every key the bridge puts (docs/bridge.md, docs/deployment.md).

The trial test runs the real thing: the manager with mTLS + ACL, a PKI *without* a ``bridge``
certificate (the plant's host needs only the twin's), the emulated MCU and the bridge on
python-can ``udp_multicast`` in separate processes. Expected values: the same trial in process
(``run_trial_inprocess``, the direct twin); the tracking metrics behind the bridge agree within
10 %, the bound of issue 5 (tests/test_bridge_trial.py, where the quantisation of the device
protocol that causes the difference is explained).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from mwomr_hil.experiment.config import load_experiment
from mwomr_hil.experiment.metrics import compute_metrics
from mwomr_hil.experiment.recorder import read_trial
from mwomr_hil.experiment.runner import run_trial_inprocess
from mwomr_hil.msgs import keys
from mwomr_hil.nodes.bridge_node import BridgeNode
from mwomr_hil.nodes.mcu_emulator_node import _bridge_command, bridge_zenoh_options
from mwomr_hil.nodes.runtime import NodeError, ZenohOptions, loopback_mesh
from mwomr_hil.security.acl import AclPolicy
from mwomr_hil.security.testing import make_pki
from nodes_support import robot_id

ROOT = Path(__file__).resolve().parents[1]


def test_the_twins_identity_may_put_everything_the_bridge_publishes() -> None:
    """Why the bridge child can run as 'twin' under the policy (acl.KEY_OWNERS)."""
    p = AclPolicy()
    for suffix in (*BridgeNode.PUBLISHES, keys.status("bridge"), keys.LOG,
                   "sync/bridge"):
        assert p.may_put("twin", suffix), suffix
    # and it gains nothing a direct twin could not already put: the keys are the same
    assert set(BridgeNode.PUBLISHES) <= {keys.ENCODERS, keys.IMU, keys.APPLIED, keys.CLOCK}


def _opt(cmd: list[str], flag: str) -> list[str]:
    return [cmd[i + 1] for i, a in enumerate(cmd) if a == flag]


def test_the_bridge_child_gets_the_twins_security_options(tmp_path: Path) -> None:
    pki = make_pki(tmp_path / "pki", names=("twin",))
    ids = str(pki["twin"].cert.parent)
    twin = ZenohOptions(mode="peer", listen=("tls/127.0.0.1:7501",),
                        connect=("tls/127.0.0.1:7500",), multicast_scouting=False,
                        tls_dir=ids, tls_name="twin", mtls=False, acl=True)
    from mwomr_hil.bridge.settings import TransportSettings
    cmd = _bridge_command(TransportSettings(), twin, "r0", ["--config", "x.yaml"])
    assert _opt(cmd, "--tls-dir") == [ids] and _opt(cmd, "--tls-name") == ["twin"]
    assert "--acl" in cmd and "--no-mtls" in cmd
    assert _opt(cmd, "--connect") == ["tls/127.0.0.1:7501", "tls/127.0.0.1:7500"]
    assert _opt(cmd, "--listen") == ["tls/[::]:0"]  # Zenoh's peer default, over TLS
    assert _opt(cmd, "--mode") == ["peer"] and "--no-multicast-scouting" in cmd
    # without security: no security options, a plain tcp listener (Zenoh's default)
    plain = bridge_zenoh_options(ZenohOptions(connect=("tcp/127.0.0.1:7500",)))
    assert plain.tls_name is None and not plain.acl and plain.listen == ("tcp/[::]:0",)


def test_no_endpoint_to_dial_is_an_error_naming_the_options() -> None:
    """Zenoh's defaults (the twin on an OS-chosen port, no connect): the child could not
    reach the twin; the error says what to pass (it used to build a child that dialed
    nothing, with multicast scouting off)."""
    for opts in (ZenohOptions(), ZenohOptions(listen=("tcp/127.0.0.1:0",))):
        with pytest.raises(NodeError, match=r"pass --listen ENDPOINT .* or --connect "
                                            r"ENDPOINT, or a --zenoh-config file"):
            bridge_zenoh_options(opts)


def test_unix_socket_endpoints_are_dialed_as_given(tmp_path: Path) -> None:
    """A unixsock-stream/ address is a path: no port (one ending ':0' is not an OS-chosen
    port) and no wildcard host to rewrite (the old parsing dropped the first and rewrote
    '/0.0.0.0:' inside the second's path)."""
    odd = (f"unixsock-stream/{tmp_path}/run:0", f"unixsock-stream/{tmp_path}/0.0.0.0:1/t.sock")
    child = bridge_zenoh_options(ZenohOptions(listen=odd))
    assert child.connect == odd
    # the manager's mesh (loopback_mesh with a socket directory): the twin's own socket and
    # the ones it connects to, as given
    mesh = loopback_mesh(["manager", "twin", "controller"], socket_dir=str(tmp_path))
    child = bridge_zenoh_options(mesh["twin"])
    assert child.connect == (*mesh["twin"].listen, *mesh["twin"].connect)
    assert all(ep.startswith(f"unixsock-stream/{tmp_path}/") for ep in child.connect)


def test_the_bridge_child_of_a_zenoh_config_file(tmp_path: Path) -> None:
    """The twin's settings in a --zenoh-config file (deploy/zenoh/pc-twin-mtls.json5 style):
    the child reads the same file (its TLS and access control), dials the endpoints the twin
    listens on and connects to, and does not take the twin's own listening port."""
    pki = make_pki(tmp_path / "pki", names=("twin",))
    i = pki["twin"]
    conf = tmp_path / "twin.json5"
    conf.write_text(json.dumps({
        "mode": "client", "connect": {"endpoints": ["tls/127.0.0.1:7447"]},
        "listen": {"endpoints": ["tls/0.0.0.0:7448"]},
        "transport": {"link": {"protocols": ["tls"], "tls": {
            "root_ca_certificate": str(i.ca), "connect_certificate": str(i.cert),
            "connect_private_key": str(i.key), "listen_certificate": str(i.cert),
            "listen_private_key": str(i.key), "enable_mtls": True}}}}))
    child = bridge_zenoh_options(ZenohOptions(config_file=str(conf)))
    assert child.config_file == str(conf) and child.mode == "peer"
    assert child.connect == ("tls/127.0.0.1:7448", "tls/127.0.0.1:7447")
    assert child.listen == ("tls/[::]:0",)
    child.to_config()  # a configuration Zenoh accepts (TLS on, every endpoint tls/)


@pytest.mark.parametrize("via", ["can", "serial"])
def test_lockstep_trial_behind_the_bridge_over_mtls_and_acl(tmp_path: Path, via: str) -> None:
    # no 'bridge' certificate: the plant's host holds only the twin's identity; can: the
    # emulated MCU on udp_multicast, serial: on a pseudo-terminal pair
    pki = make_pki(tmp_path / "pki", names=("manager", "twin", "estimator", "controller"))
    ids = pki["twin"].cert.parent
    exp = yaml.safe_load((ROOT / "experiments" / "paper_lemniscate.yaml").read_text())
    exp.update(name=f"lemniscate-{via}-mtls", controllers=["bfanftsmc"], duration_s=1.5,
               robot_id=robot_id("sec"))
    exp.pop("windows", None)  # 'steady' starts at 20 s, after this short trial
    exp["plant"]["via"] = via
    cfg = tmp_path / "exp.yaml"
    cfg.write_text(yaml.safe_dump(exp, sort_keys=False))
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "mwomr_hil.cli", "run", str(cfg), "--out",
                        str(out), "--no-figures", "--tls-dir", str(ids), "--tls-name",
                        "manager", "--acl"],
                       capture_output=True, text=True, timeout=300)  # liveness bound
    logs = "".join(f"\n--- {p.name}\n{p.read_text(errors='replace')[-1500:]}"
                   for p in sorted((out / "logs").glob("*.log")))
    assert r.returncode == 0, r.stdout[-1500:] + r.stderr[-1500:] + logs
    (entry,) = json.loads((out / "report.json").read_text())["trials"]
    assert entry.get("faulted") in (None, ""), entry["faulted"]
    trial = load_experiment(cfg).trials[0]
    assert trial.plant.via == via
    meta, res = read_trial(entry["mcap"])
    assert entry["samples"] == trial.n_steps == 150  # 1.5 s at 100 Hz, every step ran
    # what the bridge child put crossed the mTLS links and the policy: in lockstep the MCU
    # sends one sample per step and the bridge marks each with one clock; an applied command
    # per wheel command (a deadman trip on a loaded host would add zero-voltage ones)
    for suffix in (keys.ENCODERS, keys.IMU, keys.CLOCK):
        assert meta["counts"][suffix] == trial.n_steps, (suffix, meta["counts"])
    assert meta["counts"][keys.APPLIED] >= trial.n_steps
    assert meta["counts"][keys.CMD] == trial.n_steps
    assert meta["counts"].get(keys.status("bridge"), 0) > 0
    ref = compute_metrics(run_trial_inprocess(trial), trial)
    got = compute_metrics(res, trial)
    for axis in ("x", "y", "theta"):
        for m in ("rmse", "maxe"):
            a, b = ref[axis][m], got[axis][m]
            print(f"mTLS+ACL {via} {axis} {m}: direct {a:.6g}, behind the bridge {b:.6g}")
            assert b == pytest.approx(a, rel=0.10), (axis, m, a, b)  # issue 5: within 10 %
