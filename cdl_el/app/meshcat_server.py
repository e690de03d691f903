"""``python -m cdl_el.app.meshcat_server [--port P]``: meshcat's ZMQ/websocket bridge.

The same server as ``meshcat.servers.zmqserver``, plus a fixed web port: without
``--port`` a busy default port moves to the next free one (meshcat's behaviour); a busy
``--port`` fails with one line ``error: ...`` that :class:`cdl_el.app.playback.MeshcatServer`
turns into a clear message.
"""

from __future__ import annotations

import argparse
import contextlib
import sys


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--port", type=int, default=None)
    args = p.parse_args(argv)
    from meshcat.servers.zmqserver import ZMQWebSocketBridge

    try:
        bridge = ZMQWebSocketBridge(host="127.0.0.1", port=args.port)
    except OSError as exc:
        print(f"error: port {args.port} is busy ({exc.strerror}); choose another --port or "
              "omit it to take the next free one", flush=True)
        return 2
    print(f"zmq_url={bridge.zmq_url}", flush=True)
    print(f"web_url={bridge.web_url}", flush=True)
    with contextlib.suppress(KeyboardInterrupt):
        bridge.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
