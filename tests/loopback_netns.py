"""A network namespace with nothing but loopback, for the Ray tests and the scale-out bench.

Ray registers each node under the first routable address it finds on the machine, whatever
``--node-ip-address`` says, and its processes then listen on and talk to that address. Run in a
namespace made here (``ip netns add``, only ``lo`` up), 127.0.0.1 is the only address there is,
so every Ray process of a test stays on this machine's loopback. Needs root and iproute2.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys
import uuid
from collections.abc import Iterator


def available() -> str | None:
    """None when a namespace can be made here, else the reason it cannot."""
    if not sys.platform.startswith("linux"):
        return "network namespaces are Linux's"
    if os.geteuid() != 0:
        return "making a network namespace needs root"
    if not shutil.which("ip"):
        return "iproute2's ip is not installed"
    return None


@contextlib.contextmanager
def loopback_namespace() -> Iterator[list[str]]:
    """Yield the command prefix (``ip netns exec NAME``) that runs a process in a fresh
    namespace whose only interface, ``lo``, is up; the namespace is deleted on exit (its
    processes should have ended by then: they lose nothing but the name)."""
    reason = available()
    if reason:
        raise RuntimeError(reason)
    name = f"nsray-{uuid.uuid4().hex[:10]}"
    subprocess.run(["ip", "netns", "add", name], check=True, capture_output=True)
    prefix = ["ip", "netns", "exec", name]
    try:
        subprocess.run([*prefix, "ip", "link", "set", "lo", "up"], check=True, capture_output=True)
        links = subprocess.run(
            [*prefix, "ip", "-o", "link", "show", "up"], check=True, capture_output=True, text=True
        ).stdout.splitlines()
        up = [line.split(":")[1].strip() for line in links]
        if up != ["lo"]:
            raise RuntimeError(f"namespace {name} has interfaces besides lo up: {up}")
        yield prefix
    finally:
        subprocess.run(["ip", "netns", "del", name], capture_output=True)
