"""The router's access control for one experiment, generated from it (never a hand-kept list).

Default deny; subjects are certificate common names (mTLS, services/core/certs.py):
- everyone may subscribe (samples, liveliness, liveliness queries) under ``adaptlab/<loop>/**``;
- the plant alone puts the plant's keys (y, applied, truth, clock, timing, params) and run/status; the
  logger alone its receipt ``logger/written``;
- controller ``<name>`` puts only its own ``controller/<name>/*`` (its u among them: no
  certificate can put another controller's u) and its token ``alive/controller/<name>``; the
  others likewise their own keys and token;
- each service answers queries on its own ``<service>/config`` only, and only the operator may
  query config keys (the exceptions: a precompensator reads the reference's window, a
  controller the r it missed, ``reference/history``);
- the operator puts nothing; ``up``'s supervisor (its own certificate) only ``run/supervisor``;
- a second router of the lab (``up --routers 2``, the router certificate) may hand on anything.
Two rules of Zenoh's access control shape this (docs/deploy.md): a subscription passes only if a
rule's key list contains its key expression, and the router forwards samples and declarations
only where an egress rule allows them, so the delivery rules are egress for everyone.
"""

from __future__ import annotations

from typing import Any

from services.core.certs import OPERATOR, ROUTER, SUPERVISOR, identity
from services.core.experiment import Experiment
from services.core.keys import Keys

INGRESS, EGRESS = "ingress", "egress"
MESSAGES = ["put", "delete", "declare_subscriber", "declare_queryable", "query", "reply",
            "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]


def identities_of(exp: Experiment) -> list[str]:
    """The certificate names a deployment of the experiment needs (the router's aside)."""
    return [identity(s) for s in exp.services] + [OPERATOR, SUPERVISOR]


def _puts(service: str) -> list[str]:
    """Keys (after ``adaptlab/<loop>/``) that ``service`` publishes."""
    if service == "plant":
        return ["plant/y", "plant/applied", "plant/truth", "plant/clock", "plant/timing",
                "plant/params", "run/status", "rejects/plant"]
    if service.startswith("controller/"):
        return [f"{service}/*", f"rejects/{service}"]
    if service.startswith("precomp/"):
        return [f"{service}/*", f"rejects/{service}"]
    if service == "reference":
        return ["reference/r", "reference/params", "rejects/reference"]
    return ["logger/written", f"rejects/{service}"]  # the logger


def _rule(rid: str, messages: list[str], flows: list[str], keys: list[str]) -> dict[str, Any]:
    return {"id": rid, "messages": messages, "flows": flows, "permission": "allow", "key_exprs": keys}


def acl_for(exp: Experiment) -> dict[str, Any]:
    """Zenoh's ``access_control`` table for a router serving the experiment's loop."""
    root = Keys(exp.loop).root
    under = [f"{root}/**"]
    rules = [
        _rule("read", ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
              [INGRESS, EGRESS], under),
        # what the router hands on to others: samples, tokens, replies, queries to queryables
        _rule("deliver", ["put", "delete", "liveliness_token", "reply", "query", "declare_queryable"],
              [EGRESS], under),
        _rule("operate", ["query"], [INGRESS], [f"{root}/**/config"]),
        _rule("supervise", ["put"], [INGRESS], [f"{root}/run/supervisor"]),  # `up`'s own events
        # a second router of the lab (`up --routers 2`) hands on whatever its clients may send
        _rule("mesh", MESSAGES, [INGRESS, EGRESS], under),
    ]
    subjects: list[dict[str, Any]] = [{"id": "everyone"},
                                      {"id": OPERATOR, "cert_common_names": [OPERATOR]},
                                      {"id": SUPERVISOR, "cert_common_names": [SUPERVISOR]},
                                      {"id": ROUTER, "cert_common_names": [ROUTER]}]
    policies = [{"id": "everyone", "rules": ["read", "deliver"], "subjects": ["everyone"]},
                {"id": OPERATOR, "rules": ["operate"], "subjects": [OPERATOR]},
                {"id": SUPERVISOR, "rules": ["supervise"], "subjects": [SUPERVISOR]},
                {"id": ROUTER, "rules": ["mesh"], "subjects": [ROUTER]}]
    for svc in exp.services:
        ident = identity(svc)
        own = [f"own-{ident}"]
        rules.append(_rule(own[0], ["put", "delete"], [INGRESS], [f"{root}/{k}" for k in _puts(svc)]))
        rules.append(_rule(f"token-{ident}", ["liveliness_token"], [INGRESS],  # and its experiment
                           [f"{root}/alive/{svc}", f"{root}/experiment/{svc}/*"]))
        serves = [f"{root}/{svc}/config"] + ([f"{root}/reference/history"] if svc == "reference" else [])
        rules.append(_rule(f"serve-{ident}", ["declare_queryable", "reply"], [INGRESS], serves))
        own += [f"token-{ident}", f"serve-{ident}"]
        if svc.startswith("controller/"):  # r missed before it joined (services/reference)
            rules.append(_rule(f"history-{ident}", ["query"], [INGRESS], [f"{root}/reference/history"]))
            own.append(f"history-{ident}")
        if svc.startswith("precomp/"):  # m must fit the reference's window (services/precomp)
            rules.append(_rule(f"window-{ident}", ["query"], [INGRESS], [f"{root}/reference/config"]))
            own.append(f"window-{ident}")
        subjects.append({"id": ident, "cert_common_names": [ident]})
        policies.append({"id": ident, "rules": own, "subjects": [ident]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}
