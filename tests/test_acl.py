"""The generated access control, read as the router applies it (pure): who may put what.
docs/deploy.md's table says the operator puts nothing and only `up`'s supervisor puts its events."""

from __future__ import annotations

import fnmatch

import pytest
from conftest import EXPERIMENTS

from services.core.acl import acl_for, identities_of
from services.core.certs import OPERATOR, ROUTER, SUPERVISOR
from services.core.experiment import load

ROOT = "adaptlab/mrac_swap"


def _matches(pattern: str, key: str) -> bool:
    """Zenoh's ``*`` (one chunk) and ``**`` (any chunks), enough for the generated rules."""
    if pattern.endswith("/**"):
        return key == pattern[:-3] or key.startswith(pattern[:-2])
    parts, keys = pattern.split("/"), key.split("/")
    return len(parts) == len(keys) and all(p == "*" or fnmatch.fnmatchcase(k, p) and "/" not in k
                                           for p, k in zip(parts, keys, strict=True))


def may(acl: dict, ident: str, message: str, key: str, flow: str = "ingress") -> bool:
    """Whether the router lets ``ident`` (a certificate's common name) send ``message`` on ``key``."""
    rules = {r["id"]: r for r in acl["rules"]}
    subjects = {s["id"]: s for s in acl["subjects"]}
    for pol in acl["policies"]:
        who = [subjects[s] for s in pol["subjects"]]
        if not any("cert_common_names" not in s or ident in s["cert_common_names"] for s in who):
            continue
        for rid in pol["rules"]:
            r = rules[rid]
            if message in r["messages"] and flow in r["flows"] and \
                    any(_matches(p, key) for p in r["key_exprs"]):
                return True
    return acl["default_permission"] == "allow"


@pytest.fixture(scope="module")
def acl() -> dict:
    return acl_for(load(EXPERIMENTS / "mrac_swap.toml"))


def test_the_operator_puts_nothing_and_only_the_supervisor_puts_its_events(acl: dict) -> None:
    keys = [f"{ROOT}/{k}" for k in ("run/supervisor", "run/status", "controller/slow/u", "plant/y",
                                    "controller/slow/state", "reference/r")]
    assert not any(may(acl, OPERATOR, m, k) for m in ("put", "delete") for k in keys)
    assert may(acl, OPERATOR, "query", f"{ROOT}/plant/config")  # what it is for: get and set
    assert may(acl, SUPERVISOR, "put", f"{ROOT}/run/supervisor")
    assert not any(may(acl, SUPERVISOR, "put", k) for k in keys[1:])
    assert not may(acl, SUPERVISOR, "query", f"{ROOT}/plant/config")
    whoever = [i for i in identities_of(load(EXPERIMENTS / "mrac_swap.toml")) if i != SUPERVISOR]
    assert not any(may(acl, i, "put", f"{ROOT}/run/supervisor") for i in whoever)


def test_each_service_announces_only_its_own_experiment(acl: dict) -> None:
    assert may(acl, "controller-slow", "liveliness_token", f"{ROOT}/experiment/controller/slow/abc")
    assert not may(acl, "controller-slow", "liveliness_token", f"{ROOT}/experiment/controller/fast/abc")
    assert not may(acl, "controller-slow", "liveliness_token", f"{ROOT}/experiment/plant/abc")
    assert may(acl, "plant", "liveliness_token", f"{ROOT}/experiment/plant/abc")


def test_the_second_router_hands_on_what_clients_may_send(acl: dict) -> None:
    for m in ("put", "delete", "liveliness_token", "declare_subscriber", "query", "reply"):
        assert may(acl, ROUTER, m, f"{ROOT}/controller/slow/u")
        assert not may(acl, ROUTER, m, "adaptlab/another_loop/controller/slow/u")


def test_a_controller_may_put_its_own_u_only(acl: dict) -> None:
    """Issue 23, item 2: the u key names the controller, so the router can tell them apart (the
    real router refusing it is tests/test_secure.py's impersonation test)."""
    for me, other in (("slow", "fast"), ("fast", "slow")):
        assert may(acl, f"controller-{me}", "put", f"{ROOT}/controller/{me}/u")
        assert not may(acl, f"controller-{me}", "put", f"{ROOT}/controller/{other}/u")
    for ident in ("plant", "reference", "logger", OPERATOR, SUPERVISOR):
        assert not any(may(acl, ident, "put", f"{ROOT}/controller/{c}/u") for c in ("slow", "fast"))
