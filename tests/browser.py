"""Headless Chromium for tests, driven over the DevTools protocol on a pipe (no extra package):
open a page, take screenshots in real time until one shows what the test waits for. Chromium's
own `--screenshot --virtual-time-budget` shoots a WebAssembly page while it is still loading."""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
import time

import numpy as np

FLAGS = ["--headless=new", "--no-sandbox", "--disable-gpu-sandbox", "--enable-unsafe-swiftshader"]
FLAGS += ["--use-angle=swiftshader", "--window-size=800,600"]


def available() -> bool:
    return shutil.which("chromium") is not None


class Browser:
    """`chromium --remote-debugging-pipe`: it reads commands on fd 3 and answers on fd 4, one JSON
    message each, ended by a NUL byte."""

    def __init__(self, flags=FLAGS):
        r_in, self.w_in = os.pipe()
        self.r_out, w_out = os.pipe()
        cmd = f'exec chromium "$@" 3<&{r_in} 4>&{w_out}'  # bash: dash redirects one-digit fds only
        self.p = subprocess.Popen(
            ["bash", "-c", cmd, "bash", *flags, "--remote-debugging-pipe", "about:blank"],
            pass_fds=(r_in, w_out),
            stdout=subprocess.DEVNULL,
            stderr=open(os.environ.get("GIGA_BROWSER_LOG", os.devnull), "w"),
        )
        os.close(r_in)
        os.close(w_out)
        self.buf, self.n = b"", 0
        self.events: list[dict] = []  # every event chromium sent (console messages, exceptions)

    def call(self, method: str, session: str | None = None, **params) -> dict:
        self.n += 1
        msg = {"id": self.n, "method": method, "params": params, **({"sessionId": session} if session else {})}
        os.write(self.w_in, json.dumps(msg).encode() + b"\0")
        while True:
            while b"\0" not in self.buf:
                chunk = os.read(self.r_out, 1 << 20)
                if not chunk:
                    raise RuntimeError("chromium closed its DevTools pipe")
                self.buf += chunk
            raw, self.buf = self.buf.split(b"\0", 1)
            m = json.loads(raw)
            if "method" in m:
                self.events.append(m)
            if m.get("id") == self.n:
                if "error" in m:
                    raise RuntimeError(f"{method}: {m['error']}")
                return m["result"]

    def open(self, url: str) -> str:
        """A new page at `url`; returns its session."""
        target = self.call("Target.createTarget", url=url)["targetId"]
        return self.call("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]

    def evaluate(self, session: str, expr: str, timeout_s: float = 60.0):
        """The value of a JavaScript expression in the page (awaited when it is a promise)."""
        r = self.call(
            "Runtime.evaluate",
            session=session,
            expression=expr,
            awaitPromise=True,
            returnByValue=True,
            timeout=int(timeout_s * 1000),
        )
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expr}: {r['exceptionDetails'].get('exception', {}).get('description', r)}")
        return r["result"].get("value")

    def console_errors(self) -> list[str]:
        """Errors the pages logged or threw (Runtime.enable must have been called on the session)."""
        out = []
        for e in self.events:
            p = e.get("params", {})
            if e["method"] == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
                out.append(" ".join(str(a.get("value", a.get("description", ""))) for a in p.get("args", [])))
            elif e["method"] == "Runtime.exceptionThrown":
                d = p.get("exceptionDetails", {})
                out.append(d.get("exception", {}).get("description") or d.get("text", "exception"))
        return out

    def screenshot(self, session: str) -> np.ndarray:
        """The page as BGR uint8 [H, W, 3]."""
        import cv2

        png = base64.b64decode(self.call("Page.captureScreenshot", session=session, format="png")["data"])
        return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)

    def wait_for(self, session: str, shows, timeout_s: float = 90.0, every_s: float = 1.0) -> np.ndarray:
        """Screenshots until `shows(image)` is true (or the time is up); returns the last one."""
        t0 = time.time()
        while True:
            img = self.screenshot(session)
            if shows(img) or time.time() - t0 > timeout_s:
                return img
            time.sleep(every_s)

    def close(self) -> None:
        self.p.kill()
        self.p.wait()
        os.close(self.w_in)
        os.close(self.r_out)

    def __enter__(self) -> "Browser":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
