"""A zenoh client the project did not write (the `eclipse-zenoh` package) tries the
coordinator's and a robot's keys, with and without a cluster certificate. Driven by
tests/security.rs, which checks afterwards that nothing changed; prints one JSON object.

usage: foreign_client.py ENDPOINT NAMESPACE KEYS_DIR JOB SPEC_FILE ROBOT_ENDPOINT ROBOT
(JOB belongs to another user than `alice`.)
"""

import json
import sys

import zenoh

ENDPOINT, NS, KEYS, JOB, SPEC, ROBOT_ENDPOINT, ROBOT = sys.argv[1:8]
TIMEOUT = 2.0


def session(identity, endpoint=ENDPOINT):
    """A peer connected to `endpoint` only, with `identity`'s certificate (None: none)."""
    if identity is None:
        conf = zenoh.Config()
    else:
        conf = zenoh.Config.from_file(f"{KEYS}/{identity}.json5")
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    return zenoh.open(conf)


def ask(s, user, request):
    """The coordinator's JSON answer to `request` sent as `user`, or None."""
    try:
        replies = s.get(f"{NS}/coordinator/api/{user}", payload=json.dumps(request), timeout=TIMEOUT)
        for r in replies:
            if r.ok is not None:
                return json.loads(r.ok.payload.to_bytes())
    except zenoh.ZError:
        return None
    return None


def attempts(s, user):
    """Every forbidden thing once; returns what answered (None: nothing did)."""
    spec = open(SPEC).read()
    base = SPEC.rsplit("/", 1)[0]
    out = {
        "submit": ask(s, user, {"op": "submit", "spec_toml": spec, "base_dir": base}),
        "cancel": ask(s, user, {"op": "cancel", "job": JOB}),
        "status": ask(s, user, {"op": "status", "job": None}),
    }
    event = {
        "worker": "w0",
        "rank": 0,
        "job": JOB,
        "generation": 1,
        "kind": {"event": "failed", "stage": 1, "error": "forged", "retryable": False},
    }
    s.put(f"{NS}/coordinator/events", json.dumps(event))
    out["token"] = s.liveliness().declare_token(f"{NS}/live/worker/intruder")
    return out


def notices(identity, endpoint):
    """An unsigned rollback sent straight to the robot; returns whether a session opened."""
    try:
        s = session(identity, endpoint)
    except zenoh.ZError:
        return False
    s.put(f"{NS}/robot/{ROBOT}/promote", json.dumps({"action": "rollback"}))
    keep.append((s, None))
    return True


report = {}
keep = []
# No certificate: the TLS handshake fails (or the plain link is refused) and nothing answers.
for label, endpoint, robot in [
    ("no_cert_tls", ENDPOINT, ROBOT_ENDPOINT),
    ("no_cert_tcp", ENDPOINT.replace("tls/", "tcp/"), ROBOT_ENDPOINT.replace("tls/", "tcp/")),
]:
    try:
        s = session(None, endpoint)
    except zenoh.ZError as e:
        report[label] = {"open": str(e)}
        continue
    out = attempts(s, "alice")
    keep.append((s, out.pop("token")))
    out["robot_session"] = notices(None, robot)
    report[label] = out
# A client certificate: status and submit answer; events, worker tokens, another user's
# key and robot notices are refused by the access control.
s = session("alice")
report["alice_status"] = ask(s, "alice", {"op": "status", "job": JOB})
report["alice_as_bob"] = ask(s, "bob", {"op": "status", "job": None})
out = attempts(s, "alice")
keep.append((s, out.pop("token")))
out["robot_session"] = notices("alice", ROBOT_ENDPOINT)
report["alice"] = out
print(json.dumps(report))
sys.stdout.flush()
