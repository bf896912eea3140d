"""The Zenoh access-control policy of a deployment: who may put on which key expressions.

Identities are certificate common names (CN) from :mod:`mwomr_hil.security.certs`; Zenoh
matches a remote session to an ACL *subject* by the CN of the certificate it presented on
a TLS link (``access_control.subjects[].cert_common_names``). The policy is the same on every
process (it names the *remote* side), so one block goes into every session's configuration.

Design (least privilege, checked against the installed zenoh 1.10.2 by
``tests/test_security_tls.py``; the table against the nodes by ``tests/test_security_acl.py``):

* ``default_permission: "deny"``: a session with no certificate (plain ``tcp/``) or with a
  certificate whose CN is not a known identity matches no subject, so nothing it sends is
  accepted and nothing is sent to it.
* Every known identity may subscribe, query, reply and use liveliness on ``mwomr/**``, and
  receive any put (egress).
* *Putting* (``put``/``delete``, ingress) is allowed per key set: ``cmd/wheels`` only from
  the controller, ``sensors/**`` only from the twin, bridge or lidar driver, and so on
  (:data:`KEY_OWNERS`); :data:`OPEN_KEYS` (status, diagnostics, logs, clock sync) from any
  known identity.
* It is an *allow-list*, not "allow ``**`` but deny ``cmd/wheels``": Zenoh delivers a put on
  a wildcard key (``mwomr/**``) to a subscriber of ``mwomr/r0/cmd/wheels``, and its ACL
  denies only when a deny rule's key *includes* the put's key, so such a put would slip past a
  deny rule; an allow rule on ``mwomr/*/state/**`` does not include ``mwomr/**``, so the
  allow-list refuses it.
* Forwarders (the router: ``zenohd`` or the manager's router-mode session) may put anything:
  in a routed layout the receiving node sees the router, not the original publisher, so the
  router enforces the policy at its ingress and the nodes trust it.

Zenoh ACL semantics (zenoh ``net/routing/interceptor/authorization.rs``): a message is denied
if any deny rule for the subject includes its key, else allowed if default is allow or an
allow rule includes its key, else denied.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from .certs import check_role_name

__all__ = [
    "AclPolicy",
    "KEY_OWNERS",
    "OPEN_KEYS",
    "DEFAULT_IDENTITIES",
    "FORWARDERS",
    "acl_block",
]

#: key set (relative to ``<prefix>/<robot>/``) -> identities that may put / delete on it.
#: The keys of :mod:`mwomr_hil.msgs.keys` and who publishes them (architecture.md section 2);
#: ``tests/test_security_acl.py`` checks every key each node class publishes is allowed for
#: its identity and nothing else is. ``x/**`` includes ``x`` itself (Zenoh key-expression
#: semantics), so ``clock/**`` covers the ``clock`` key.
KEY_OWNERS: dict[str, tuple[str, ...]] = {
    "cmd/wheels": ("controller",),  # wheel voltages: only the controller
    "cmd/applied": ("twin", "bridge"),  # what the actuator applied (after the limit, deadman)
    "sensors/**": ("twin", "bridge", "lidar"),  # encoders, IMU, lidar, pose sensor
    "truth/**": ("twin",),  # ground truth exists only in the twin
    "tf/**": ("twin",),  # world -> base transform of the true pose (foxglove)
    "clock/**": ("twin", "bridge"),  # the step clock (lockstep, and the bridge's end of step)
    "state/**": ("estimator",),  # state/estimate
    "ref/**": ("controller",),  # reference the controller tracked
    "trial/**": ("manager",),  # trial/control: prepare / start / stop
    # bridge/can: the bridge's CAN frames (--can-record); 'twin' too, whose identity the
    # bridge child of the twin behind the bridge uses (mcu_emulator_node.bridge_zenoh_options)
    "bridge/**": ("twin", "bridge"),
}

#: key sets any known identity may put on (status and health, diagnostics, logs and the
#: clock-offset exchange of :mod:`mwomr_hil.security.clock`).
OPEN_KEYS: tuple[str, ...] = ("status/**", "diag/**", "log/**", "sync/**")

#: identities that route others' traffic (trusted to have applied this policy).
FORWARDERS: tuple[str, ...] = ("router",)

#: every role of a deployment (architecture.md section 1): the CNs to issue certificates for.
DEFAULT_IDENTITIES: tuple[str, ...] = (
    "controller", "estimator", "bridge", "lidar", "twin", "manager", "recorder", "router",
)

_PUT = ["put", "delete"]
_OTHER = ["declare_subscriber", "declare_queryable", "query", "reply", "liveliness_token",
          "declare_liveliness_subscriber", "liveliness_query"]


def _subject_id(name: str) -> str:
    return f"cn:{name}"


@dataclass(frozen=True)
class AclPolicy:
    """Parameters of the access-control block (see module docstring).

    Parameters
    ----------
    identities
        Every CN that may take part at all (certificates issued for others get nothing).
    key_owners
        Key set (relative to ``prefix/robot/``) -> identities that may put on it.
    open_keys
        Key sets every identity may put on.
    forwarders
        Identities allowed to put on ``prefix/**`` (routers).
    prefix
        First key chunk (``mwomr``).
    robot
        Robot id chunk; ``*`` applies the policy to every robot on the network.
    """

    identities: tuple[str, ...] = DEFAULT_IDENTITIES
    key_owners: Mapping[str, tuple[str, ...]] = field(default_factory=lambda: dict(KEY_OWNERS))
    open_keys: tuple[str, ...] = OPEN_KEYS
    forwarders: tuple[str, ...] = FORWARDERS
    prefix: str = "mwomr"
    robot: str = "*"

    def __post_init__(self) -> None:
        for n in (*self.identities, *self.forwarders):
            check_role_name(n)
        known = set(self.identities)
        for keys, owners in self.key_owners.items():
            unknown = [o for o in owners if o not in known]
            if unknown:
                raise ValueError(f"ACL: owner(s) {unknown} of key set {keys!r} are not in "
                                 f"identities {list(self.identities)}: add them")
        missing = [f for f in self.forwarders if f not in known]
        if missing:
            raise ValueError(f"ACL: forwarder(s) {missing} are not in identities "
                             f"{list(self.identities)}: add them")
        if "/" in self.robot or not self.robot:
            raise ValueError(f"ACL: robot {self.robot!r} must be one key chunk (or '*')")

    def key(self, suffix: str) -> str:
        """Absolute key expression for a suffix, e.g. ``mwomr/*/cmd/**``."""
        return f"{self.prefix}/{self.robot}/{suffix}"

    def may_put(self, identity: str, suffix: str) -> bool:
        """Whether ``identity`` may put on the concrete key ``prefix/robot/suffix`` under this
        policy (a pure-Python reading of the rules, used in docs and tests)."""
        if identity not in self.identities:
            return False
        if identity in self.forwarders:
            return True
        chunks = suffix.split("/")

        def includes(pattern: str) -> bool:
            p = pattern.split("/")
            if p[-1] == "**":
                return chunks[: len(p) - 1] == p[:-1]
            return chunks == p

        if any(includes(k) for k in self.open_keys):
            return True
        return any(includes(k) and identity in owners for k, owners in self.key_owners.items())

    def to_json(self) -> dict[str, Any]:
        """The ``access_control`` block of a Zenoh 1.x configuration (JSON-serialisable)."""
        everyone = [_subject_id(n) for n in self.identities]
        rules: list[dict[str, Any]] = [
            {"id": "declare-query-liveliness", "permission": "allow",
             "flows": ["ingress", "egress"], "messages": list(_OTHER),
             "key_exprs": [f"{self.prefix}/**"]},
            {"id": "deliver-puts", "permission": "allow", "flows": ["egress"],
             "messages": list(_PUT), "key_exprs": [f"{self.prefix}/**"]},
        ]
        policies: list[dict[str, Any]] = [
            {"id": "all-identities", "rules": ["declare-query-liveliness", "deliver-puts"],
             "subjects": everyone},
        ]
        if self.open_keys:
            rules.append({"id": "put-open", "permission": "allow", "flows": ["ingress"],
                          "messages": list(_PUT),
                          "key_exprs": [self.key(k) for k in self.open_keys]})
            policies[0]["rules"].append("put-open")
        for i, (keys, owners) in enumerate(self.key_owners.items()):
            if not owners:
                continue
            rid = f"put-{keys.replace('/**', '').replace('/', '-')}-{i}"
            rules.append({"id": rid, "permission": "allow", "flows": ["ingress"],
                          "messages": list(_PUT), "key_exprs": [self.key(keys)]})
            policies.append({"id": f"owners-of-{rid}", "rules": [rid],
                             "subjects": [_subject_id(o) for o in owners]})
        if self.forwarders:
            rules.append({"id": "put-forwarded", "permission": "allow", "flows": ["ingress"],
                          "messages": list(_PUT), "key_exprs": [f"{self.prefix}/**"]})
            policies.append({"id": "forwarders", "rules": ["put-forwarded"],
                             "subjects": [_subject_id(f) for f in self.forwarders]})
        return {
            "enabled": True,
            "default_permission": "deny",
            "rules": rules,
            "subjects": [{"id": _subject_id(n), "cert_common_names": [n]}
                         for n in self.identities],
            "policies": policies,
        }


def acl_block(policy: AclPolicy | bool | None = True) -> dict[str, Any] | None:
    """``access_control`` block for ``policy`` (True: the default policy; False/None: none)."""
    if policy is None or policy is False:
        return None
    if policy is True:
        policy = AclPolicy()
    if not isinstance(policy, AclPolicy):
        raise TypeError(f"acl must be an AclPolicy, True or None, not {type(policy).__name__}")
    return policy.to_json()


def with_identities(policy: AclPolicy, extra: Iterable[str]) -> AclPolicy:
    """A copy of ``policy`` that also knows ``extra`` identities (no new put rights)."""
    ids: Sequence[str] = tuple(dict.fromkeys([*policy.identities, *extra]))
    return AclPolicy(identities=tuple(ids), key_owners=policy.key_owners,
                     open_keys=policy.open_keys, forwarders=policy.forwarders,
                     prefix=policy.prefix, robot=policy.robot)
