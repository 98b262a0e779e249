"""The router's access-control list for a fleet: zenoh 1.x ``access_control``, subjects by certificate common name.

Default deny. Every vehicle ``v`` (certificate CN ``v``) may only
  publish its frames ``egomotion/v1/vehicles/v/frames`` and declare its token ``egomotion/v1/vehicles/v``,
  subscribe to its own results ``egomotion/v1/workers/*/vehicles/v/motion`` and ``.../errors``, and follow the
  worker tokens;
and receive only those results, the worker tokens and the subscriptions to its frames (so that it sees that a
worker serves it). Workers (their CNs) may subscribe to every vehicle's frames, follow the tokens and query the
workers' status; each worker certificate ``NAME`` publishes results, declares its worker token and answers status
queries in its own key space only (worker ids ``NAME`` and ``INSTANCE.NAME``, ``egomotion.security.identity``), so
no worker certificate can answer as another's worker. The other routers of a deployment of several (their
CNs) carry everything under the protocol's prefix both ways: each router enforces the rules of its own clients, and
what reaches it from a linked router was admitted by that router's. Nobody else gets anything, the admin space
(``@/**``) included: it is not in any rule.
"""
from __future__ import annotations

from itertools import combinations
from typing import Iterable

from ..protocol import keys
from .identity import worker_key_spaces


def _rule(rule_id: str, flow: str, messages: Iterable[str], key_exprs: Iterable[str]) -> dict:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": list(messages),
            "key_exprs": list(key_exprs)}


def worker_rules() -> list[dict]:
    """What every worker may send (ingress at the router) and receive (egress), outside its own key space."""
    tokens = [keys.WORKER_TOKENS, keys.VEHICLE_TOKENS]
    results = [keys.ALL_MOTION, keys.ALL_ERRORS]
    return [
        _rule("workers-frames-in", "ingress", ["declare_subscriber"], [keys.ALL_FRAMES]),
        _rule("workers-frames-out", "egress", ["put"], [keys.ALL_FRAMES]),
        # subscriptions travel to the publishers' side: zenoh filters puts nobody wants there, and a publisher's
        # matching status (the SDK's wait_for_worker) comes from them
        _rule("workers-results-out", "egress", ["declare_subscriber"], results),
        _rule("workers-tokens-in", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], tokens),
        _rule("workers-tokens-out", "egress", ["liveliness_token", "reply"], tokens),
        _rule("workers-status-in", "ingress", ["query"], [keys.ALL_WORKER_STATUS]),
        _rule("workers-status-out", "egress", ["declare_queryable", "query", "reply"], [keys.ALL_WORKER_STATUS]),
    ]


def own_worker_rules(name: str) -> list[dict]:
    """What the workers of certificate ``name`` may send in their own key space only: results, their worker
    tokens, their status queryables and replies."""
    return [_rule(f"worker-{name}-own-in", "ingress", ["put", "liveliness_token", "declare_queryable", "reply"],
                  worker_key_spaces(name))]


# every message kind of zenoh's ACL: a router link forwards all of them
_ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable", "liveliness_token",
                 "declare_liveliness_subscriber", "liveliness_query"]


def router_rules() -> list[dict]:
    """What a linked router may send and receive: anything on the protocol's keys (not the admin space)."""
    protocol = [f"{keys.PREFIX}/**"]
    return [_rule("routers-in", "ingress", _ALL_MESSAGES, protocol),
            _rule("routers-out", "egress", _ALL_MESSAGES, protocol)]


def _vehicle_rules(name: str, chunk: str) -> list[dict]:
    """The rules of the vehicle(s) whose id is the key chunk ``chunk`` (an id, or ``*`` for any)."""
    vehicle = f"{keys.PREFIX}/vehicles/{chunk}"
    own_results = [keys.vehicle_results(chunk, topic) for topic in keys.RESULT_TOPICS]
    return [
        _rule(f"{name}-frames-in", "ingress", ["put"], [f"{vehicle}/frames"]),
        _rule(f"{name}-frames-out", "egress", ["declare_subscriber"], [f"{vehicle}/frames"]),
        _rule(f"{name}-token-in", "ingress", ["liveliness_token"], [vehicle]),
        _rule(f"{name}-results-in", "ingress", ["declare_subscriber"], own_results),
        _rule(f"{name}-results-out", "egress", ["put"], own_results),
        _rule(f"{name}-workers-in", "ingress", ["declare_liveliness_subscriber", "liveliness_query"],
              [keys.WORKER_TOKENS]),
        _rule(f"{name}-workers-out", "egress", ["liveliness_token", "reply"], [keys.WORKER_TOKENS]),
    ]


def vehicle_rules(vehicle: str) -> list[dict]:
    """What vehicle ``vehicle`` may send and receive: its own keys, and the worker tokens."""
    return _vehicle_rules(keys.check_id(vehicle), vehicle)


def embedded_acl(protocols: Iterable[str] = ("tcp",)) -> dict:
    """The ``access_control`` of a router whose only worker runs in the router's own session (``egomotion serve``):
    every client that connects over ``protocols`` is a vehicle, any vehicle (no identity without certificates), and
    may also query the workers' status (the health check). No client may declare a worker token, publish a result
    or read the admin space; the router's own session is not subject to the ACL, so its worker is."""
    rules = [*_vehicle_rules("clients", "*"),
             _rule("clients-status-in", "ingress", ["query"], [keys.ALL_WORKER_STATUS]),
             _rule("clients-status-out", "egress", ["reply", "declare_queryable"], [keys.ALL_WORKER_STATUS])]
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": [{"id": "clients", "link_protocols": sorted(set(protocols))}],
            "policies": [{"id": "clients", "rules": [r["id"] for r in rules], "subjects": ["clients"]}]}


def fleet_acl(vehicles: Iterable[str], workers: Iterable[str], routers: Iterable[str] = ()) -> dict:
    """The ``access_control`` section: ``workers``, ``vehicles`` and the linked ``routers`` (the deployment's other
    routers; none for a single router) are certificate common names (vehicle CN = vehicle id). A worker serves as
    its certificate's name, or as ``INSTANCE.NAME`` when replicas share one certificate."""
    vehicles, workers, routers = sorted(set(vehicles)), sorted(set(workers)), sorted(set(routers))
    if not workers:
        raise ValueError("a fleet needs at least one worker certificate name")
    groups = {"vehicle": set(vehicles), "worker": set(workers), "router": set(routers)}
    for (a, names_a), (b, names_b) in combinations(groups.items(), 2):
        if names_a & names_b:
            raise ValueError(f"names both a {a} and a {b}: {sorted(names_a & names_b)}")
    for name, other in ((n, o) for n in workers for o in workers if n != o and o.endswith("." + n)):
        raise ValueError(f"worker certificate names {name!r} and {other!r}: the ids '<instance>.{name}' of the "
                         f"first include the second's; choose names that do not end in '.<another name>'")
    common = worker_rules()
    rules = list(common)
    subjects, policies = [], []
    for worker in workers:
        own = own_worker_rules(worker)
        rules += own
        subjects.append({"id": f"worker-{worker}", "cert_common_names": [worker]})
        policies.append({"id": f"worker-{worker}", "rules": [r["id"] for r in [*common, *own]],
                         "subjects": [f"worker-{worker}"]})
    if routers:
        linked = router_rules()
        rules += linked
        subjects.append({"id": "routers", "cert_common_names": routers})
        policies.append({"id": "routers", "rules": [r["id"] for r in linked], "subjects": ["routers"]})
    for vehicle in vehicles:
        own = vehicle_rules(vehicle)
        rules += own
        subjects.append({"id": f"vehicle-{vehicle}", "cert_common_names": [vehicle]})
        policies.append({"id": f"vehicle-{vehicle}", "rules": [r["id"] for r in own], "subjects": [f"vehicle-{vehicle}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}
