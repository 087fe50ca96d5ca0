"""An outsider's Zenoh client (PyPI eclipse-zenoh 1.10.2, code nobody on the project
wrote) against aerotouch's routers: without a certificate, with a certificate from
another CA, and with the ground's certificate on keys the ground may not send on.

argv[1]: a JSON file {"routers": {name: endpoint}, "ca": path, "ground": [pem, key],
"foreign": [pem, key], "sim": [pem, key], "other_vehicle": [pem, key], "vehicle": name,
"payloads": {name: hex}}. Prints `RESULT <JSON>`, what each attempt got, then keeps its
sessions (the fake token, the impostor service) open until its stdin closes, so the
test checks the vehicle while they are there.
"""
import json
import os
import sys
import time

import zenoh

a = json.load(open(sys.argv[1]))
v = a["vehicle"]
key = lambda tail: f"aerotouch/{v}/{tail}"
payload = lambda name: bytes.fromhex(a["payloads"][name])
out = {}


def config(endpoint, ca=None, identity=None):
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps([endpoint]))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/timeout_ms", "3000")
    c.insert_json5("connect/exit_on_failure", "true")
    c.insert_json5("transport/shared_memory/enabled", "false")
    if ca:
        c.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(ca))
    if identity:
        # Zenoh sends its certificate only with mTLS on.
        c.insert_json5("transport/link/tls/enable_mtls", "true")
        c.insert_json5("transport/link/tls/connect_certificate", json.dumps(identity[0]))
        c.insert_json5("transport/link/tls/connect_private_key", json.dumps(identity[1]))
    return c


def everything(s, tag):
    """All an attacker would try once in: command, set, fake, inject."""
    s.put(key("cmd/mode"), payload("align"))
    s.put(key("cmd/force"), payload("force_cmd"))
    replies = list(s.get(key("cmd/params"), payload=payload("set_limit"), timeout=3.0))
    out[tag + "-set-replies"] = len(replies)


def flood(s, puts, fake):
    """20 rounds of fake telemetry (when there is one) and each (key tail, payload name)."""
    for i in range(20):
        if fake:
            s.put(key("telemetry/state"), fake)
        for tail, name in puts:
            s.put(key(tail), payload(name))
        time.sleep(0.05)
    return 20


def refused(tag, c):
    """An attempt that must not get a session."""
    print(tag, file=sys.stderr, flush=True)
    try:
        s = zenoh.open(c)
    except Exception as e:  # zenoh.ZError
        out[tag] = "refused: " + str(e).splitlines()[0][:160]
        return
    out[tag] = "opened"
    everything(s, tag)
    time.sleep(1.0)
    s.close()


for name, endpoint in a["routers"].items():
    plain = "tcp/" + endpoint.split("/", 1)[1]
    refused(f"{name}-plain-tcp", config(plain))
    refused(f"{name}-no-certificate", config(endpoint, ca=a["ca"]))
    refused(f"{name}-foreign-ca", config(endpoint, ca=a["ca"], identity=a["foreign"]))

# The ground's certificate, on keys only the vehicle or its simulator may send on; and the
# simulator's certificate from off the vehicle (the ground's router).
sessions = []
for name, endpoint in a["routers"].items():
    print(f"{name}: the ground's certificate", file=sys.stderr, flush=True)
    s = zenoh.open(config(endpoint, ca=a["ca"], identity=a["ground"]))
    sessions.append(s)
    # Allowed to the ground: a parameter read, so the session is a working one.
    replies = [r for r in s.get(key("cmd/params"), payload=payload("get"), timeout=3.0) if r.ok]
    out[f"{name}-ground-get-replies"] = len(replies)
    # A real telemetry message (heard on a session of its own, so none of it arrives
    # late at the wide subscription below), its force changed to 42 N, published back as
    # the vehicle's.
    listener = zenoh.open(config(endpoint, ca=a["ca"], identity=a["ground"]))
    real = []
    sub = listener.declare_subscriber(key("telemetry/state"), lambda smp: real.append(bytes(smp.payload.to_bytes())))
    deadline = time.time() + 5.0
    while not real and time.time() < deadline:
        time.sleep(0.05)
    out[f"{name}-ground-heard-telemetry"] = len(real) > 0
    sub.undeclare()
    listener.close()
    fake = None
    if real:
        msg = json.loads(real[-1])
        msg["seq"] += 1000
        msg["body"]["control"]["force_n"] = 42.0
        msg["body"]["control"]["f_d_n"] = 42.0
        fake = json.dumps(msg).encode()
    # Everything below must be dropped by the router's access control.
    token = s.liveliness().declare_token(key("alive/onboard"))
    impostor = s.declare_queryable(key("cmd/params"), lambda q: q.reply(key("cmd/params"), b'{"fake": true}'))
    wide = []
    # (Our own puts come back to it from our own session, not through the router.)
    wide_sub = s.declare_subscriber(f"aerotouch/{v}/**", lambda smp: wide.append(bytes(smp.payload.to_bytes())))
    out[f"{name}-ground-forbidden-sent"] = flood(s, [("sim/fault", "camera_off"), ("sim/force", "sim_force")], fake)
    time.sleep(1.0)
    ours = {fake, payload("camera_off"), payload("sim_force")}
    out[f"{name}-ground-wide-subscription-samples"] = sum(1 for w in wide if w not in ours)
    out[f"{name}-ground-wide-subscription-own"] = sum(1 for w in wide if w in ours)
    sessions.append((token, impostor, wide_sub))
    print(f"{name}: done", file=sys.stderr, flush=True)

# The simulator's own certificate, but from off the vehicle: through the ground's router,
# as the vehicle (fake telemetry) and as the simulator (a fault).
s = zenoh.open(config(a["routers"]["ground"], ca=a["ca"], identity=a["sim"]))
out["ground-sim-identity-forbidden-sent"] = flood(s, [("sim/fault", "camera_off"), ("sim/force", "sim_force")], fake)
sessions.append(s)

# Another vehicle's certificate (same CA): as this vehicle at the ground's router, and
# commanding this vehicle at its own router.
for name, endpoint in a["routers"].items():
    s = zenoh.open(config(endpoint, ca=a["ca"], identity=a["other_vehicle"]))
    t = s.liveliness().declare_token(key("alive/onboard"))
    out[f"{name}-other-vehicle-forbidden-sent"] = flood(s, [("cmd/mode", "align"), ("cmd/force", "force_cmd")], fake)
    sessions.append((s, t))

time.sleep(1.0)
print("RESULT " + json.dumps(out), flush=True)
# Hold every session (the token, the impostor service) until the test has looked.
sys.stdin.read()
os._exit(0)
