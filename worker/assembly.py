"""The live model of a process: parts from ``{prefix}/model/**`` (subscription and a first
query for late joiners), checked, and assembled into one classifier when they change."""

from __future__ import annotations

import logging
import threading
import time

import zenoh

from stacklsh import parts
from stacklsh.snapshot import SnapshotError
from worker.bus import Keys, Stats

log = logging.getLogger(__name__)


class Assembler:
    """Holds the latest encoding, shard and context parts; :meth:`model` assembles them."""

    def __init__(self, keys: Keys, stats: Stats):
        self.keys, self.stats = keys, stats
        self._lock = threading.Lock()
        self.encoding: dict | None = None
        self._shards: dict[int, dict[int, dict]] = {}  # encoding id -> shard -> part
        self._context: dict[int, dict] = {}  # encoding id -> part
        self._cached = (None, 0)
        self._dirty = False
        self.updated = 0.0  # when a part last arrived

    # -- intake -----------------------------------------------------------------------------
    def offer(self, payload: bytes) -> bool:
        """Take one part (raw bytes from the bus); a bad one is counted and dropped."""
        try:
            doc = parts.unpack_part(payload)
            with self._lock:
                self._take(doc)
            return True
        except SnapshotError as exc:
            self.stats.reject("model", "bad_part")
            log.warning("dropped a model part: %s", exc)
            return False

    def _take(self, doc: dict) -> None:
        kind = doc["part"]
        if kind == "encoding":
            doc = parts.check_encoding(doc)
            if self.encoding is None or self.encoding["id"] != doc["id"]:
                if self.encoding is not None:
                    log.info("the fleet's encoding changed (%x -> %x)", self.encoding["id"], doc["id"])
                self.encoding = doc
                self._dirty = True
            return
        enc = doc.get("encoding")
        if not isinstance(enc, int):
            raise SnapshotError(f"{kind} part without an encoding id")
        if self.encoding is not None and enc == self.encoding["id"]:
            if kind == "shard":
                parts.check_shard(self.encoding, doc)
            else:
                parts.check_context(self.encoding, doc)
        store = self._shards.setdefault(enc, {}) if kind == "shard" else self._context
        key = doc.get("shard") if kind == "shard" else enc
        old = store.get(key)
        if old is None or doc["version"] >= old["version"]:
            store[key] = doc
            self._dirty = True
            self.updated = time.time()
        if len(self._shards) > 4:  # parts of long-gone encodings
            for stale in [e for e in self._shards if self.encoding is None or e != self.encoding["id"]][:-2]:
                del self._shards[stale]

    def subscribe(self, session: zenoh.Session):
        """Subscribe to the parts and ask the fleet for the current ones (late joiner)."""
        sub = session.declare_subscriber(self.keys.model("**"), lambda s: self.offer(s.payload.to_bytes()))
        self.query(session)
        return sub

    def query(self, session: zenoh.Session, timeout: float = 2.0) -> int:
        n = 0
        for reply in session.get(self.keys.model("**"), timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE):
            if reply.ok is not None:
                n += self.offer(reply.ok.payload.to_bytes())
        return n

    # -- the model ----------------------------------------------------------------------------
    def model(self):
        """``(model, version)``: the assembled model, or ``(None, 0)`` while none can label."""
        with self._lock:
            if not self._dirty:
                return self._cached
            enc = self.encoding
            if enc is None:
                return None, 0
            shards = dict(self._shards.get(enc["id"], {}))
            context = self._context.get(enc["id"])
            self._dirty = False
        try:
            for part in shards.values():
                parts.check_shard(enc, part)
            if context is not None:
                parts.check_context(enc, context)
            built = parts.assemble(enc, shards, context)
        except SnapshotError as exc:
            self.stats.reject("model", "bad_part")
            log.warning("cannot assemble the model: %s", exc)
            return self._cached
        with self._lock:
            self._cached = built
        return built

    def info(self) -> dict:
        """What ``GET /v1/model`` reports."""
        model, version = self.model()
        with self._lock:
            enc = self.encoding
            shards = dict(self._shards.get(enc["id"], {})) if enc else {}
            context = self._context.get(enc["id"]) if enc else None
        now = time.time()
        doc = {"version": version, "ready": model is not None, "encoding": f"{enc['id']:x}" if enc else None}
        if enc:
            p = enc["params"]
            doc.update(bits=p["bits"], hamming_radius=p["hamming_radius"], folds=p["folds"], features=p["features"], n_classes=enc["n_classes"])
            if p.get("class_table") is not None:
                doc["class_table"] = p["class_table"]
        if model is not None:
            doc.update(
                codes_populated=int((model.slot_of_code_ > 0).sum()), points_learned=int(model.points_learned_),
                stacked=bool(model.serves_stacked),
            )
        else:
            doc.update(codes_populated=0, points_learned=0, stacked=False)
        doc["parts"] = {
            **{f"shard/{i}": {"version": s["version"], "age_s": now - s.get("stamp", now)} for i, s in sorted(shards.items())},
            **({"context": {"version": context["version"], "age_s": now - context.get("stamp", now)}} if context else {}),
        }
        return doc
