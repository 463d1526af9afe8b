#!/usr/bin/env python3
"""The loopback demo for a long while, watched: a soak (not a CI test).

Starts the built teleop-server and teleop-client on loopback (simulated
stage and hand, both recording), and every SAMPLE seconds reads both
processes' resident memory (/proc/PID/status VmRSS) and their status lines
(overrun counts, state). At the end it stops both (SIGINT: the server ramps
the stage down) and prints one JSON document on stdout: RSS over time, loop
overruns per minute, holds, the records' completeness (rows in the file
against loop ticks) and the link's loss, from both summaries.

    cargo build --workspace --release
    tools/soak.py --minutes 30 > soak.json

Options: --minutes M (default 30), --sample S (default 10), --preset NAME
(default loopback), --bin-dir DIR (default target/release), --keep DIR
(keep the records there; default a temporary directory, removed).
"""
import argparse
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_kib(pid):
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


class Watched:
    """A child whose stderr is read line by line; the last overrun count
    its status lines gave, and every line kept for the end."""

    def __init__(self, name, argv, pattern):
        self.name = name
        self.proc = subprocess.Popen(
            argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        self.pattern = re.compile(pattern)
        self.overruns = None
        self.lines = []
        self.stdout = ""
        self.err_thread = threading.Thread(target=self._read_err, daemon=True)
        self.err_thread.start()
        self.out_thread = threading.Thread(target=self._read_out, daemon=True)
        self.out_thread.start()

    def _read_err(self):
        for line in self.proc.stderr:
            self.lines.append(line.rstrip("\n"))
            m = self.pattern.search(line)
            if m:
                self.overruns = int(m.group(1))

    def _read_out(self):
        self.stdout = self.proc.stdout.read()

    def wait_for(self, text, timeout_s):
        end = time.time() + timeout_s
        while time.time() < end:
            if any(text in l for l in self.lines):
                return
            if self.proc.poll() is not None:
                break
            time.sleep(0.1)
        tail = "\n".join(self.lines[-20:])
        sys.exit(f"soak: {self.name} did not say {text!r} within {timeout_s} s:\n{tail}")

    def finish(self, timeout_s):
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.out_thread.join(5)
        self.err_thread.join(5)
        try:
            return json.loads(self.stdout)
        except ValueError:
            tail = "\n".join(self.lines[-20:])
            sys.exit(f"soak: {self.name} printed no summary (exit {self.proc.returncode}):\n{tail}")


def rows_in(path):
    with open(path, "rb") as f:
        n = sum(1 for _ in f)
    return max(n - 1, 0)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--sample", type=float, default=10.0)
    ap.add_argument("--preset", default="loopback")
    ap.add_argument("--bin-dir", default=os.path.join(os.path.dirname(__file__), "..", "target", "release"))
    ap.add_argument("--keep", default=None)
    a = ap.parse_args()
    if not (a.minutes > 0 and a.sample > 0):
        sys.exit("soak: --minutes and --sample must be > 0")
    bins = {b: os.path.join(a.bin_dir, b) for b in ("teleop-server", "teleop-client")}
    for b, p in bins.items():
        if not os.access(p, os.X_OK):
            sys.exit(f"soak: {p} not found: run `cargo build --workspace --release` first")
    work = a.keep or tempfile.mkdtemp(prefix="teleop-soak-")
    os.makedirs(work, exist_ok=True)
    srv_rec, cli_rec = os.path.join(work, "server.csv"), os.path.join(work, "client.csv")
    listen = f"tcp/127.0.0.1:{free_port()}"
    rig = f"soak{os.getpid()}"
    common = ["--rig", rig, "--preset", a.preset, "--json"]
    srv = Watched(
        "teleop-server",
        [bins["teleop-server"], *common, "--listen", listen, "--record", srv_rec,
         "--view", "lines", "--status-every", "1"],
        r"overruns (\d+)",
    )
    srv.wait_for("ready:", 120)
    duration_s = a.minutes * 60.0
    cli = Watched(
        "teleop-client",
        [bins["teleop-client"], *common, "--connect", listen, "--record", cli_rec,
         "--ui", "lines", "--status-every", "1", "--duration", str(duration_s)],
        r"ovr (\d+)",
    )
    cli.wait_for("ENGAGED", 120)
    start = time.time()
    samples = []
    while cli.proc.poll() is None:
        samples.append({
            "t_s": round(time.time() - start, 1),
            "server_rss_kib": rss_kib(srv.proc.pid),
            "client_rss_kib": rss_kib(cli.proc.pid),
            "server_overruns": srv.overruns,
            "client_overruns": cli.overruns,
        })
        time.sleep(a.sample)
    cj = cli.finish(60)
    srv.proc.send_signal(signal.SIGINT)
    sj = srv.finish(120)

    def per_minute(key):
        pts = [(s["t_s"], s[key]) for s in samples if s[key] is not None]
        out = []
        for m in range(int(a.minutes)):
            inside = [v for t, v in pts if m * 60 <= t <= (m + 1) * 60]
            if len(inside) >= 2:
                out.append(inside[-1] - inside[0])
        return out

    def rss_summary(key):
        v = [s[key] for s in samples if s[key] is not None]
        if not v:
            return None
        n = max(len(v) // 10, 1)
        return {
            "first_kib": v[0],
            "last_kib": v[-1],
            "max_kib": max(v),
            "growth_after_first_tenth_kib": v[-1] - v[n - 1],
        }

    srv_ticks = sj["slave_loop"]["ticks"]
    cli_ticks = cj["master_loop"]["ticks"]
    report = {
        "command": " ".join(sys.argv),
        "preset": a.preset,
        "minutes": a.minutes,
        "server_rss": rss_summary("server_rss_kib"),
        "client_rss": rss_summary("client_rss_kib"),
        "server_overruns_per_minute": per_minute("server_overruns"),
        "client_overruns_per_minute": per_minute("client_overruns"),
        "server_overruns_total": sj["slave_loop"]["overruns"],
        "client_overruns_total": cj["master_loop"]["overruns"],
        "holds": sj["holds"],
        "hold_alarms": sj.get("hold_alarms"),
        "client_link_losses": cj.get("link_losses"),
        "server_state_final_at_client": cj.get("server_state_final"),
        "server_record": {
            "ticks": srv_ticks,
            "rows_in_file": rows_in(srv_rec),
            "rows_written": sj["record"]["rows_written"],
            "rows_dropped": sj["record"]["rows_dropped"],
        },
        "client_record": {
            "ticks": cli_ticks,
            "rows_in_file": rows_in(cli_rec),
            "rows_written": cj["record"]["rows_written"],
            "rows_dropped": cj["record"]["rows_dropped"],
        },
        "link_to_slave": {k: sj["link_to_slave"].get(k) for k in ("received", "accepted", "lost", "late", "rtt_p50_s", "rtt_p99_s")},
        "link_to_master": {k: cj["link_to_master"].get(k) for k in ("received", "accepted", "lost", "late", "rtt_p50_s", "rtt_p99_s")},
        "samples": samples,
        "exit": {"server": srv.proc.returncode, "client": cli.proc.returncode},
    }
    print(json.dumps(report, indent=1))
    if not a.keep:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
