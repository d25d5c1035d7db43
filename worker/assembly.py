"""The live model of a process: parts from ``{prefix}/model/**`` (subscription and a first
query for late joiners), checked, and assembled into one classifier when they change."""

from __future__ import annotations

import logging
import threading
import time

import zenoh

from stacklsh import parts
from stacklsh.encoding import Encoding
from stacklsh.snapshot import SnapshotError
from worker.bus import Keys, Stats

log = logging.getLogger(__name__)


class PartRefused(SnapshotError):
    """A part not taken; ``reason`` labels the refusal in the metrics."""

    def __init__(self, reason: str, message: str):
        super().__init__(message, reason)


#: encodings kept aside, beside the current one, until parts of theirs arrive
_KEPT_ENCODINGS = 4


class _Handles:
    """Several declarations undeclared as one."""

    def __init__(self, *handles):
        self.handles = handles

    def undeclare(self) -> None:
        for h in self.handles:
            h.undeclare()


class Assembler:
    """Holds the latest encoding, shard and context parts; :meth:`model` assembles them.

    What it takes is checked: a part must come on its own key (``model/shard/{i}`` for shard
    i, ``model/context``, ``model/encoding``), be consistent with its encoding, and be newer
    than the one held (a replay of the same version changes nothing, an older one is
    refused). A new encoding replaces the current one only once the fleet has learned on it
    (its shard 0 part arrived), or when the current one cannot label yet: an encoding alone
    never takes the live model away.
    """

    def __init__(self, keys: Keys, stats: Stats):
        self.keys, self.stats = keys, stats
        self._lock = threading.Lock()
        self.encoding: Encoding | None = None
        self._waiting: dict[int, Encoding] = {}  # encoding id -> encodings not current yet
        self._shards: dict[int, dict[int, dict]] = {}  # encoding id -> shard -> part
        self._context: dict[int, dict] = {}  # encoding id -> part
        self._cached = (None, 0)
        self._dirty = False
        self.updated = 0.0  # when a part last arrived

    # -- intake -----------------------------------------------------------------------------
    def offer(self, payload: bytes, key: str | None = None) -> bool:
        """Take one part (raw bytes from the bus, and the key it came on); a bad one is
        counted and dropped."""
        if key == self.keys.model("bootstrap"):
            return False  # a whole model for the learners, not a part
        try:
            doc = parts.unpack_part(payload)
            if key is not None:
                self._check_key(doc, key)
            with self._lock:
                self._take(doc)
            return True
        except SnapshotError as exc:
            self.stats.reject("model", "bad_part" if exc.reason == "malformed" else exc.reason)
            log.warning("dropped a model part: %s", exc)
            return False

    def _check_key(self, doc: dict, key: str) -> None:
        kind = doc["part"]
        own = self.keys.model(f"shard/{doc.get('shard')}" if kind == "shard" else kind)
        if key != own:
            raise PartRefused("wrong_key", f"a {kind} part on {key}: its key is {own}")

    def _take(self, doc: dict) -> None:
        kind = doc["part"]
        if kind == "encoding":
            self._take_encoding(parts.check_encoding(doc))
            return
        enc_id = doc.get("encoding")
        if not isinstance(enc_id, int):
            raise SnapshotError(f"{kind} part without an encoding id")
        enc = self.encoding if self.encoding is not None and self.encoding.id == enc_id else self._waiting.get(enc_id)
        if enc is not None:
            (parts.check_shard if kind == "shard" else parts.check_context)(enc, doc)
        store = self._shards.setdefault(enc_id, {}) if kind == "shard" else self._context
        key = doc.get("shard") if kind == "shard" else enc_id
        old = store.get(key)
        if old is not None and doc["version"] <= old["version"]:
            if doc["version"] < old["version"]:
                raise PartRefused("stale", f"{kind} part version {doc['version']}: version {old['version']} is held")
            return  # the same version again: nothing new
        store[key] = doc
        self.updated = time.time()
        if enc_id in self._waiting and kind == "shard" and key == 0:
            self._switch(self._waiting.pop(enc_id))
        if self.encoding is not None and enc_id == self.encoding.id:
            self._dirty = True
        for stale in [e for e in self._shards if e != enc_id and (self.encoding is None or e != self.encoding.id)][:-_KEPT_ENCODINGS]:
            del self._shards[stale]
            self._context.pop(stale, None)

    def _take_encoding(self, encoding: Encoding) -> None:
        if self.encoding is not None and self.encoding.id == encoding.id:
            return
        if self.encoding is None or 0 not in self._shards.get(self.encoding.id, {}) or 0 in self._shards.get(encoding.id, {}):
            self._switch(encoding)  # the current one cannot label, or the fleet has learned on the new one
            return
        self._waiting[encoding.id] = encoding
        while len(self._waiting) > _KEPT_ENCODINGS:
            self._waiting.pop(next(iter(self._waiting)))
        log.info("encoding %x waits for parts learned on it; %x labels meanwhile", encoding.id, self.encoding.id)

    def _switch(self, encoding: Encoding) -> None:
        if self.encoding is not None:
            log.info("the fleet's encoding changed (%x -> %x)", self.encoding.id, encoding.id)
        self.encoding = encoding
        self._waiting.pop(encoding.id, None)
        self._dirty = True

    def subscribe(self, session: zenoh.Session):
        """Subscribe to the parts and ask the fleet for the current ones (late joiner), and
        again whenever a learner's liveliness token appears: a learner back from a restart, or
        every learner once this process's router is back (parts put while it was away are
        lost to it). Returns a handle with ``undeclare``."""
        sub = session.declare_subscriber(self.keys.model("**"), lambda s: self.offer(s.payload.to_bytes(), str(s.key_expr)))

        def on_learner(sample):
            if sample.kind == zenoh.SampleKind.PUT:  # not from Zenoh's own thread: a query waits for replies
                threading.Thread(target=self.query, args=(session,), daemon=True).start()

        tokens = session.liveliness().declare_subscriber(self.keys.alive("learner", "*"), on_learner)
        self.query(session)
        return _Handles(sub, tokens)

    def query(self, session: zenoh.Session, timeout: float = 2.0) -> int:
        n = 0
        for reply in session.get(self.keys.model("**"), timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE):
            if reply.ok is not None:
                n += self.offer(reply.ok.payload.to_bytes(), str(reply.ok.key_expr))
        return n

    # -- the model ----------------------------------------------------------------------------
    def has_parts(self) -> bool:
        """Whether any learner's part has come (the fleet has learned something)."""
        with self._lock:
            return any(self._shards.values()) or bool(self._context)

    def model(self):
        """``(model, version)``: the assembled model, or ``(None, 0)`` while none can label."""
        with self._lock:
            if not self._dirty:
                return self._cached
            enc = self.encoding
            if enc is None:
                return None, 0
            shards = dict(self._shards.get(enc.id, {}))
            context = self._context.get(enc.id)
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
            shards = dict(self._shards.get(enc.id, {})) if enc else {}
            context = self._context.get(enc.id) if enc else None
        now = time.time()
        doc = {"version": version, "ready": model is not None, "encoding": f"{enc.id:x}" if enc else None}
        if enc:
            p = enc.params
            doc.update(bits=p["bits"], hamming_radius=p["hamming_radius"], folds=p["folds"], features=p["features"], scale=float(p.get("scale", 1.0)),
                       online_replay=float(p.get("online_replay", 0.0)), n_classes=enc.n_classes)
            doc["rows_replayed"] = sum(int(s.get("rows_replayed", 0)) for s in shards.values())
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
