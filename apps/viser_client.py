"""A minimal client of viser's websocket protocol, what a browser tab does on the wire: report a
camera (viser counts a client as connected from then on), send GUI edits, keep every message the
server sends (decoded from viser's documented layout: sizes, zstd msgpack, then 8-byte aligned
binary buffers that placeholders {"__binary_index", "dtype"} point to). For tests and benchmarks."""

from __future__ import annotations

import threading
import time

import numpy as np


def decode_window(raw: bytes) -> list[dict]:
    """The messages of one server -> client window (viser's documented layout: sizes, zstd msgpack,
    then 8-byte aligned binary buffers that placeholders {"__binary_index", "dtype"} point to)."""
    import msgspec
    import zstandard

    n_inner, n_comp = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:16], "little")
    inner = msgspec.msgpack.decode(zstandard.ZstdDecompressor().decompress(raw[16:16 + n_comp], max_output_size=n_inner))
    buffers, off = [], 16 + n_comp
    for length in inner["binaryBufferLengths"]:
        off += (8 - off % 8) % 8
        buffers.append(raw[off:off + length])
        off += length

    def fill(v):
        if isinstance(v, dict) and "__binary_index" in v:
            return np.frombuffer(buffers[v["__binary_index"]], np.dtype(v["dtype"]))
        if isinstance(v, dict):
            return {k: fill(x) for k, x in v.items()}
        if isinstance(v, list):
            return [fill(x) for x in v]
        return v
    return [fill(m) for m in inner["messages"]]


class Client:
    """A viser client over a websocket: every message received is kept, in order."""

    def __init__(self, port: int):
        import msgspec
        import viser
        from websockets.sync.client import connect

        self._msgpack = msgspec.msgpack

        self.ws = connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None)
        self.messages: list[dict] = []
        self.error: Exception | None = None
        self.lock = threading.Lock()
        threading.Thread(target=self._receive, daemon=True).start()
        # the browser reports its camera first; viser counts a client as connected from then on
        self.ws.send(self._msgpack.encode({
            "type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0], "position": [0.0, 0.0, -3.0], "fov": 1.0,
            "near": 0.01, "far": 100.0, "image_height": 480, "image_width": 640, "look_at": [0.0, 0.0, 0.0],
            "up_direction": [0.0, 0.0, 1.0]}))

    def _receive(self):
        try:
            for raw in self.ws:
                with self.lock:
                    self.messages.extend(decode_window(raw))
        except Exception as exc:  # the connection closed, or a window did not decode
            self.error = exc

    def send_gui(self, uuid: str, value) -> int:
        with self.lock:
            start = len(self.messages)
        self.ws.send(self._msgpack.encode({"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": value}}))
        return start

    def wait_for(self, pred, start: int = 0, timeout: float = 20.0):
        deadline = time.time() + timeout
        while time.time() < deadline:
            with self.lock:
                hits = [m for m in self.messages[start:] if pred(m)]
            if hits:
                return hits[-1]
            time.sleep(0.05)
        with self.lock:
            seen = [(m.get("type"), m.get("name"), list((m.get("updates") or m.get("props") or {}).keys()) if isinstance(m.get("updates") or m.get("props"), dict) else None) for m in self.messages[start:]]
        raise AssertionError(f"the server sent no such message; after {start}: {seen[:40]}; {self.error!r}")

    def settled(self, pred, start: int, quiet: float = 0.6, timeout: float = 20.0):
        """The last message matching `pred` after `start`, once none has come for `quiet` s."""
        self.wait_for(pred, start, timeout)
        while True:
            with self.lock:
                count = len(self.messages)
            time.sleep(quiet)
            with self.lock:
                if len(self.messages) == count:
                    return [m for m in self.messages[start:] if pred(m)][-1]

    def close(self):
        self.ws.close()


def splat_buffer(message) -> np.ndarray:  # -> [N, 8] u32, viser's packed Gaussians
    props = message.get("updates") or message.get("props")
    return np.asarray(props["buffer"]).view(np.uint32).reshape(-1, 8)


def is_splats(m, name: str = "/scene") -> bool:
    props = m.get("updates") or m.get("props") or {}
    return m.get("name") == name and isinstance(props, dict) and "buffer" in props
