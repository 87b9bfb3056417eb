#!/usr/bin/env python3
# Usage: .venv/bin/python scripts/forged-answers.py [DIR]
"""The forged-answer experiment of issue 13, repeated: an observer answers the estimator's and the
simulator's queries with forged replies during an authenticated `up`; count what arrives."""

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import zenoh

from common import access
from common.keys import Keys
from common.messages import Estimate
from common.runtime import zenoh_config

root = Path(sys.argv[1] if len(sys.argv) > 1 else "results/forged-answers")
creds = root / "secrets"
access.make_credentials(creds)
port = 7711
keys = Keys()
cmd = [
    sys.executable,
    "-m",
    "bodyschema.cli",
    "up",
    "--setting",
    "geometric",
    "--samples",
    "30",
    "--method",
    "al",
    "--seed",
    "7",
    "--credentials",
    str(creds),
    "--port",
    str(port),
    "--data-dir",
    str(root / "run"),
]
up = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def connect(user: str) -> zenoh.Session:
    auth = access.client_auth(user, access.read_password(creds / f"{user}.secret"))
    for _ in range(200):
        try:
            return zenoh.open(zenoh_config("client", [f"tcp/127.0.0.1:{port}"], [], auth))
        except Exception:
            time.sleep(0.1)
    raise SystemExit("cannot connect")


attacker = connect("observer")
forged_valid = Estimate("up-x", 5, np.zeros(7), np.full(28, 0.5), np.eye(28), 5, 0, True, "", time.time()).encode()
forged_invalid = json.dumps({"type": "Estimate", "v": 4, "seq": 1}).encode()
served = {"n": 0}


def answer(q: zenoh.Query) -> None:
    served["n"] += 1
    q.reply(q.key_expr, forged_valid if served["n"] % 2 else forged_invalid)


qs = [
    attacker.declare_queryable(k, answer)
    for k in (keys.latest_estimate, keys.history, keys.refined, keys.current_state)
]
asker = connect("observer")
asked = forged = honest = 0
while up.poll() is None and asked < 20:
    for reply in asker.get(keys.latest_estimate, timeout=2.0):
        if reply.ok is None:
            continue
        payload = bytes(reply.ok.payload.to_bytes())
        if payload in (forged_valid, forged_invalid):
            forged += 1
        else:
            honest += 1
    asked += 1
    time.sleep(0.2)
out, _ = up.communicate(timeout=600)
print(f"queries {asked}: forged replies received {forged}, honest {honest}")
print(f"the attacker's queryables were asked {served['n']} times")
print("up exit", up.returncode)
print(
    "\n".join(
        line
        for line in out.splitlines()
        if "after:" in line or "refined" in line or ("error" in line.lower() and "position error" not in line)
    )
)
attacker.close()
asker.close()
