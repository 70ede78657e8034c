"""A simulated valuerl task as a Python environment: `valuerl env` in a subprocess, spoken to
in JSON lines (see `valuerl env --help`). Observations come back as LeRobot-keyed dicts of
NumPy arrays, ready to send to a policy server."""

import base64
import json
import subprocess

import numpy as np


class ValuerlEnv:
    """`reset(episode)` gives the layout of episode `episode` of `valuerl eval --seed seed`."""

    def __init__(self, valuerl="valuerl", task="chip-insertion", seed=0, render=True):
        cmd = [valuerl, "env", "--task", task, "--seed", str(seed)]
        if not render:
            cmd.append("--no-render")
        self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self.spec = self._call({"cmd": "spec"})["spec"]

    def _call(self, req):
        self._proc.stdin.write(json.dumps(req) + "\n")
        self._proc.stdin.flush()
        line = self._proc.stdout.readline()
        if not line:
            raise RuntimeError("valuerl env exited")
        reply = json.loads(line)
        if "error" in reply:
            raise RuntimeError(f"valuerl env: {reply['error']}")
        return reply

    def reset(self, episode):
        r = self._call({"cmd": "reset", "episode": int(episode)})
        return to_numpy(r["obs"]), r["info"]

    def step(self, action):
        r = self._call({"cmd": "step", "action": [float(x) for x in action]})
        return to_numpy(r["obs"]), r["reward"], r["terminated"], r["truncated"], r["info"]

    def close(self):
        if self._proc.poll() is None:
            self._proc.stdin.write(json.dumps({"cmd": "close"}) + "\n")
            self._proc.stdin.flush()
            self._proc.wait(timeout=10)


def to_numpy(obs):
    out = {}
    for key, value in obs.items():
        if isinstance(value, dict):
            raw = base64.b64decode(value["rgb_base64"])
            out[key] = np.frombuffer(raw, dtype=np.uint8).reshape(value["shape"])
        else:
            out[key] = np.asarray(value, dtype=np.float32)
    return out
