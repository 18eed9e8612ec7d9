"""Where sequences keep their temporal state: in this process, or in Redis shared by replicas.

A :class:`SequenceStore` holds per sequence (``(owner, sequence_id)``, the owner being the API
key's name) its temporal state tensors, the last applied timestamp, the owner, the answer to the
last frame (replays) and the model version (weights hash) that wrote it. Two implementations:

- :class:`MemorySequenceStore` (``--state-store memory``, the default): a dict in this process,
  today's behaviour; idle sequences are evicted by the engine's janitor.
- :class:`RedisSequenceStore` (``--state-store redis://host:port/db``): one Redis shared by
  every replica, so any replica can take the next frame of any sequence and a replica that
  dies takes no state with it; idle sequences expire by Redis TTL (``PEXPIRE``).

Strict order, never twice, across replicas. The mechanism is a **per-sequence lease** plus a
**check-and-set on the last timestamp**, each step one Lua script (atomic in Redis):

1. ``register`` (when a frame is queued): its ticket joins the sequence's pending set (a sorted
   set scored by timestamp; the ticket carries its expiry, the frame's deadline, so the tickets
   of a replica that died vanish by themselves).
2. ``acquire`` (when a batcher would take the frame): refused while another replica holds the
   sequence's lease, or while a live ticket with an *older* timestamp is pending anywhere;
   otherwise the lease is taken (``SET ... PX``, lasting until the frame's deadline plus
   :data:`LEASE_MARGIN_S`) and the record's metadata comes back (last timestamp, owner, model
   version). The engine then decides as before: older than the last applied frame: 409; the
   same timestamp: the stored answer again (``replayed``); else run with the stored state.
3. ``commit`` (after the model call): only while the lease is still this frame's, and only if
   the record's last timestamp is still the one read at ``acquire`` (check-and-set); it writes
   state, timestamp and answer, refreshes the TTL, removes the ticket and frees the lease in the
   same script. A frame whose lease ran out (its replica stalled past the deadline) stores
   nothing and is answered 409, so a frame never applies twice. ``release`` frees a lease
   without writing (replays, stale frames, failures).

State and last answer are blobs beside the record, written with plain ``SET``s in the commit's
pipeline (one round trip; the script only swaps the record's pointers to them, so megabytes
never pass through Lua), and each replica keeps the states it committed (by blob key, unique
per commit, so a cached state is never stale) for the next frame if it stays there.

A sequence deleted while one of its frames runs (``DELETE`` on any replica) leaves a tombstone
under the lease's token: that frame is answered but its state is not kept, as in one process.

Versions: the record carries the writing model's version (its weights hash,
:func:`model_version`); a replica with another model treats the state as missing
(``state_reset`` with ``reset_reason="model_version"``) and overwrites it with its own.

Redis keys (``PREFIX`` = ``prismad:`` by default) name the sequence by
``sha256(owner NUL sequence_id)``, never by the raw strings; the record also stores owner and
sequence id and a record whose owner differs from the caller's is never used. One Redis server
(or a primary with replicas for failover) is assumed, not Redis Cluster (the scripts touch the
per-owner and global index keys beside the sequence's own keys).
"""

from __future__ import annotations

import collections
import hashlib
import json
import logging
import struct
import threading
import time
import urllib.parse
import uuid
from dataclasses import dataclass, field

import numpy as np

from serving.errors import ServingError

log = logging.getLogger("prismad.serving.store")

LEASE_MARGIN_S = 2.0  # a lease outlives its frame's deadline by this much (clock rates, commit)
DEFAULT_PREFIX = "prismad:"


class StoreUnavailable(ServingError):
    """The shared state store cannot be reached: retry (another replica may reach it)."""

    status = 503

    def __init__(self, message: str):
        super().__init__(message, headers={"Retry-After": "1"})


class SequenceConflict(ServingError):
    """The frame's lease ran out before its answer was stored (another replica may run it)."""

    status = 409


# -- (de)serialisation of named arrays -----------------------------------------------------
_MAGIC = b"PSA1"


def pack_arrays(arrays: dict[str, np.ndarray]) -> bytes:
    """Named arrays as one blob: magic, header length, JSON header (name, dtype, shape), data."""
    header, chunks = [], []
    for name, a in arrays.items():
        a = np.asarray(a)  # tobytes() is C order; ascontiguousarray would make 0-d arrays 1-d
        header.append([name, a.dtype.str, list(a.shape)])
        chunks.append(a.tobytes())
    head = json.dumps(header, separators=(",", ":")).encode()
    return b"".join([_MAGIC, struct.pack("<I", len(head)), head, *chunks])


def unpack_arrays(blob: bytes) -> dict[str, np.ndarray]:
    if blob[:4] != _MAGIC:
        raise ValueError("not a packed array blob")
    (n,) = struct.unpack("<I", blob[4:8])
    header = json.loads(blob[8:8 + n])
    out, offset = {}, 8 + n
    for name, dtype, shape in header:
        dt = np.dtype(dtype)
        count = int(np.prod(shape)) if shape else 1
        size = count * dt.itemsize
        if offset + size > len(blob):
            raise ValueError(f"packed array {name!r} is truncated")
        out[name] = np.frombuffer(blob, dt, count, offset).reshape(shape).copy()
        offset += size
    return out


def state_bytes(state: dict[str, np.ndarray]) -> int:
    return sum(np.asarray(a).nbytes for a in state.values())


# -- model version -------------------------------------------------------------------------
def model_version(planner) -> str:
    """The weights hash a sequence's state is tied to: ``<config>:<sha256[:16]>``.

    An exported planner carries its weights hash; a PyTorch planner's is computed from its
    parameters and buffers (what a checkpoint's ``model.safetensors`` holds); a wrapper
    (``.inner``) has its inner planner's; anything else falls back to its ``model_id``.
    """
    p, seen = planner, 0
    while p is not None and seen < 8:
        seen += 1
        cfg_name = getattr(getattr(p, "cfg", None), "name", "?")
        sha = getattr(p, "weights_sha256", None)
        if sha:
            return f"{cfg_name}:{sha[:16]}"
        model = getattr(p, "model", None)
        if model is not None and hasattr(model, "state_dict"):
            h = hashlib.sha256()
            for name, t in sorted(model.state_dict().items()):
                h.update(name.encode())
                h.update(t.detach().cpu().contiguous().numpy().tobytes())
            return f"{cfg_name}:{h.hexdigest()[:16]}"
        p = getattr(p, "inner", None)
    return str(getattr(planner, "model_id", "unknown"))


# -- records and grants --------------------------------------------------------------------
@dataclass
class SequenceMeta:
    owner: str
    sequence_id: str
    last_ts: int
    version: str
    result: dict = field(default_factory=dict)  # the last answer's scalars (FrameResult)


@dataclass
class Grant:
    """A frame's hold on its sequence: the lease token and what the record said at acquire."""

    token: str
    meta: SequenceMeta | None  # None: no record (new, expired or deleted)
    record: object = None  # the memory store's record (its state, its result)
    blobs: tuple = ()  # Redis: the keys of the record's state and answer blobs


class SequenceStore:
    """The interface the engine uses; see the module docstring for the rules."""

    shared = False  # True: other processes use the same store (versions checked)
    name = "memory"

    def register(self, key, ts: int, timeout_s: float) -> str | None:
        return None

    def acquire(self, key, ts: int, ticket: str | None, lease_s: float) -> Grant | None:
        raise NotImplementedError

    def load_state(self, key, grant: Grant) -> dict[str, np.ndarray] | None:
        raise NotImplementedError

    def load_result(self, key, grant: Grant) -> tuple[dict, dict] | None:
        """(outputs, result scalars) of the last applied frame, or None."""
        raise NotImplementedError

    def commit(self, key, grant: Grant, ticket: str | None, ts: int, version: str,
               state: dict | None, outputs: dict, result: dict, ttl_s: float,
               now: float) -> str:
        """'ok', 'deleted' (dropped meanwhile: nothing stored) or 'lost' (lease gone)."""
        raise NotImplementedError

    def release(self, key, grant: Grant | None, ticket: str | None, touch_ttl_s: float | None,
                now: float) -> None:
        raise NotImplementedError

    def delete(self, key) -> bool:
        """Drop the sequence; True if it had a record or a frame running."""
        raise NotImplementedError

    def exists(self, key) -> bool:
        raise NotImplementedError

    def live_count(self, owner: str, local_keys: set) -> int:
        """Sequences of ``owner`` with state here or in ``local_keys`` (this replica's)."""
        raise NotImplementedError

    def count(self) -> int:
        raise NotImplementedError

    def evict_idle(self, now: float, limit_s: float, keep: set) -> int:
        return 0  # shared stores expire by TTL

    def ping(self) -> tuple[bool, str]:
        return True, "ok"

    def describe(self) -> str:
        return self.name

    def close(self) -> None:
        pass


@dataclass
class _Record:
    state: dict[str, np.ndarray] | None
    last_ts: int
    outputs: dict
    result: dict
    version: str
    owner: str
    sequence_id: str
    last_used: float


class MemorySequenceStore(SequenceStore):
    """Sequences in this process's memory (one replica). The engine's own scheduling already
    keeps one frame per sequence in flight; the lease here only records that frame."""

    def __init__(self):
        self._records: dict[tuple, _Record] = {}
        self._leases: dict[tuple, str] = {}
        self._tombs: dict[tuple, str] = {}
        self._lock = threading.Lock()

    def acquire(self, key, ts, ticket, lease_s):
        with self._lock:
            if key in self._leases:
                return None
            token = uuid.uuid4().hex
            self._leases[key] = token
            rec = self._records.get(key)
            meta = None if rec is None else SequenceMeta(rec.owner, rec.sequence_id, rec.last_ts,
                                                         rec.version, rec.result)
            return Grant(token, meta, rec)

    def load_state(self, key, grant):
        rec = grant.record
        return None if rec is None else rec.state

    def load_result(self, key, grant):
        rec = grant.record
        return None if rec is None else (rec.outputs, rec.result)

    def commit(self, key, grant, ticket, ts, version, state, outputs, result, ttl_s, now):
        with self._lock:
            if self._leases.get(key) != grant.token:
                return "lost"
            del self._leases[key]
            if self._tombs.get(key) == grant.token:
                del self._tombs[key]
                return "deleted"
            if state is None:
                self._records.pop(key, None)
            else:
                self._records[key] = _Record(state, int(ts), outputs, result, version, key[0],
                                             key[1], now)
            return "ok"

    def release(self, key, grant, ticket, touch_ttl_s, now):
        with self._lock:
            if grant is not None and self._leases.get(key) == grant.token:
                del self._leases[key]
                if self._tombs.get(key) == grant.token:
                    del self._tombs[key]
            rec = self._records.get(key)
            if touch_ttl_s is not None and rec is not None:
                rec.last_used = now

    def delete(self, key):
        with self._lock:
            existed = self._records.pop(key, None) is not None
            token = self._leases.get(key)
            if token is not None:
                self._tombs[key] = token
            return existed or token is not None

    def exists(self, key):
        return key in self._records

    def live_count(self, owner, local_keys):
        with self._lock:
            stored = {k for k in self._records if k[0] == owner}
        return len(stored | {k for k in local_keys if k[0] == owner})

    def count(self):
        return len(self._records)

    def evict_idle(self, now, limit_s, keep):
        with self._lock:
            idle = [k for k, r in self._records.items()
                    if now - r.last_used > limit_s and k not in keep and k not in self._leases]
            for k in idle:
                del self._records[k]
        return len(idle)


# -- Redis ---------------------------------------------------------------------------------
# Timestamps are compared exactly as decimal strings (non-negative, no leading zeros): Lua's
# numbers are doubles, which cannot tell int64 microseconds apart past 2**53.
_LUA_COMMON = """
local function lt(a, b)
  if #a ~= #b then return #a < #b end
  return a < b
end
local function now_ms()
  local t = redis.call('TIME')
  return tonumber(t[1]) * 1000 + math.floor(tonumber(t[2]) / 1000)
end
"""

# KEYS: pending ; ARGV: ticket (ts:expiry_ms:uid without expiry filled), ts, timeout_ms
_LUA_REGISTER = _LUA_COMMON + """
local exp = now_ms() + tonumber(ARGV[3])
local member = ARGV[2] .. ':' .. exp .. ':' .. ARGV[1]
redis.call('ZADD', KEYS[1], tonumber(ARGV[2]), member)
redis.call('PEXPIRE', KEYS[1], tonumber(ARGV[3]) + 60000)
return member
"""

# KEYS: record, lease, pending ; ARGV: token, ts, lease_ms
_LUA_ACQUIRE = _LUA_COMMON + """
local now = now_ms()
local ts = ARGV[2]
local older = redis.call('ZRANGEBYSCORE', KEYS[3], '-inf', tonumber(ts) + 1)
for _, m in ipairs(older) do
  local mts, mexp = string.match(m, '^(%d+):(%d+):')
  if mts == nil or tonumber(mexp) < now then
    redis.call('ZREM', KEYS[3], m)
  elseif lt(mts, ts) then
    return {0, 'pending'}
  end
end
local cur = redis.call('GET', KEYS[2])
if cur and cur ~= ARGV[1] then return {0, 'leased'} end
redis.call('SET', KEYS[2], ARGV[1], 'PX', tonumber(ARGV[3]))
local rec = redis.call('HMGET', KEYS[1], 'meta', 'state_key', 'outputs_key')
return {1, rec[1] or '', rec[2] or '', rec[3] or ''}
"""

# KEYS: record, lease, pending, tomb, owner index, global index, new state blob, new answer blob
# ARGV: token, ticket, expected ts ('' none), new ts, ttl_ms, seq hash, mode ('put'|'del'), meta,
#       this sequence's blob key prefix (only blobs under it are ever deleted)
# The blobs were written beside the record (plain SETs in the same pipeline: no megabytes
# through Lua); the script only swaps the record's pointers to them, or drops them.
_LUA_COMMIT = _LUA_COMMON + """
local function own(k) return k and string.sub(k, 1, #ARGV[9]) == ARGV[9] end
local function drop_new()
  if ARGV[7] == 'put' then redis.call('DEL', KEYS[7], KEYS[8]) end
end
if ARGV[2] ~= '' then redis.call('ZREM', KEYS[3], ARGV[2]) end
if redis.call('GET', KEYS[2]) ~= ARGV[1] then drop_new() return 'lost' end
redis.call('DEL', KEYS[2])
if redis.call('GET', KEYS[4]) == ARGV[1] then
  redis.call('DEL', KEYS[4])
  drop_new()
  return 'deleted'
end
local cur = redis.call('HGET', KEYS[1], 'ts') or ''
if cur ~= ARGV[3] then drop_new() return 'lost' end
local old = redis.call('HMGET', KEYS[1], 'state_key', 'outputs_key')
if ARGV[7] == 'del' then
  redis.call('DEL', KEYS[1])
  for _, k in ipairs(old) do if own(k) then redis.call('DEL', k) end end
  redis.call('ZREM', KEYS[5], ARGV[6])
  redis.call('ZREM', KEYS[6], ARGV[6])
  return 'ok'
end
local ttl = tonumber(ARGV[5])
redis.call('HSET', KEYS[1], 'ts', ARGV[4], 'meta', ARGV[8], 'state_key', KEYS[7],
           'outputs_key', KEYS[8])
redis.call('PEXPIRE', KEYS[1], ttl)
redis.call('PEXPIRE', KEYS[7], ttl)
redis.call('PEXPIRE', KEYS[8], ttl)
for i, k in ipairs(old) do if own(k) and k ~= KEYS[6 + i] then redis.call('DEL', k) end end
local exp = now_ms() + ttl
redis.call('ZADD', KEYS[5], exp, ARGV[6])
redis.call('PEXPIRE', KEYS[5], ttl + 60000)
redis.call('ZADD', KEYS[6], exp, ARGV[6])
return 'ok'
"""

# KEYS: record, lease, pending, tomb, owner index, global index
# ARGV: token ('' none), ticket ('' none), touch ttl_ms ('' none), seq hash
_LUA_RELEASE = _LUA_COMMON + """
if ARGV[2] ~= '' then redis.call('ZREM', KEYS[3], ARGV[2]) end
if ARGV[1] ~= '' and redis.call('GET', KEYS[2]) == ARGV[1] then
  redis.call('DEL', KEYS[2])
  if redis.call('GET', KEYS[4]) == ARGV[1] then redis.call('DEL', KEYS[4]) end
end
if ARGV[3] ~= '' and redis.call('EXISTS', KEYS[1]) == 1 then
  local ttl = tonumber(ARGV[3])
  redis.call('PEXPIRE', KEYS[1], ttl)
  for _, k in ipairs(redis.call('HMGET', KEYS[1], 'state_key', 'outputs_key')) do
    if k then redis.call('PEXPIRE', k, ttl) end
  end
  local exp = now_ms() + ttl
  redis.call('ZADD', KEYS[5], exp, ARGV[4])
  redis.call('ZADD', KEYS[6], exp, ARGV[4])
end
return 1
"""

# KEYS: record, lease, tomb, owner index, global index ; ARGV: seq hash, blob key prefix
_LUA_DELETE = """
for _, k in ipairs(redis.call('HMGET', KEYS[1], 'state_key', 'outputs_key')) do
  if k and string.sub(k, 1, #ARGV[2]) == ARGV[2] then redis.call('DEL', k) end
end
local existed = redis.call('DEL', KEYS[1])
redis.call('ZREM', KEYS[4], ARGV[1])
redis.call('ZREM', KEYS[5], ARGV[1])
local token = redis.call('GET', KEYS[2])
if token then
  local ttl = redis.call('PTTL', KEYS[2])
  if ttl < 1 then ttl = 1000 end
  redis.call('SET', KEYS[3], token, 'PX', ttl)
  return existed + 2
end
return existed
"""

# KEYS: index ; ARGV: 'members' or 'count'
_LUA_COUNT = _LUA_COMMON + """
redis.call('ZREMRANGEBYSCORE', KEYS[1], '-inf', now_ms())
if ARGV[1] == 'count' then return redis.call('ZCARD', KEYS[1]) end
return redis.call('ZRANGE', KEYS[1], 0, -1)
"""


def seq_hash(key) -> str:
    return hashlib.sha256(f"{key[0]}\0{key[1]}".encode()).hexdigest()[:32]


def owner_hash(owner: str) -> str:
    return hashlib.sha256(owner.encode()).hexdigest()[:32]


class RedisSequenceStore(SequenceStore):
    """Sequences in one Redis shared by every replica (``redis://host:port/db``)."""

    shared = True
    name = "redis"

    def __init__(self, url: str, prefix: str = DEFAULT_PREFIX, client=None,
                 socket_timeout_s: float = 5.0, cache_mb: float = 64.0):
        try:
            import redis
        except ImportError:
            raise ValueError("--state-store redis:// needs the redis client: "
                             "pip install 'prismad[redis]'") from None
        self.url, self.prefix = url, prefix
        # States this replica committed, by blob key (unique per commit, so never stale): the
        # next frame of a sequence that stays on this replica skips the download.
        self._cache: collections.OrderedDict[str, dict] = collections.OrderedDict()
        self._cache_bytes, self._cache_limit = 0, int(cache_mb * 2**20)
        self._cache_lock = threading.Lock()
        self.cache_hits = self.cache_misses = 0
        self._redis_errors = (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError)
        self.client = client or redis.Redis.from_url(
            url, socket_timeout=socket_timeout_s, socket_connect_timeout=socket_timeout_s,
            health_check_interval=30)
        c = self.client
        self._register = c.register_script(_LUA_REGISTER)
        self._acquire = c.register_script(_LUA_ACQUIRE)
        self._commit = c.register_script(_LUA_COMMIT)
        self._release = c.register_script(_LUA_RELEASE)
        self._delete = c.register_script(_LUA_DELETE)
        self._count = c.register_script(_LUA_COUNT)

    # keys
    def _keys(self, key):
        h, p = seq_hash(key), self.prefix
        return h, {"rec": f"{p}seq:{h}", "lease": f"{p}lease:{h}", "pend": f"{p}pend:{h}",
                   "tomb": f"{p}tomb:{h}", "owner": f"{p}owner:{owner_hash(key[0])}",
                   "all": f"{p}all"}

    def _blob_prefix(self, h: str) -> str:
        return f"{self.prefix}blob:{h}:"

    def _call(self, what: str, fn, *args, **kw):
        try:
            return fn(*args, **kw)
        except self._redis_errors as exc:
            log.error("state store %s failed: %s", what, exc)
            raise StoreUnavailable(f"the sequence state store is unavailable ({what}: "
                                   f"{type(exc).__name__}); retry") from None

    def register(self, key, ts, timeout_s):
        _, k = self._keys(key)
        ms = max(1, int(timeout_s * 1000))
        member = self._call("register", self._register, keys=[k["pend"]],
                            args=[uuid.uuid4().hex, str(int(ts)), ms])
        return member.decode() if isinstance(member, bytes) else member

    def acquire(self, key, ts, ticket, lease_s):
        _, k = self._keys(key)
        token = uuid.uuid4().hex
        res = self._call("acquire", self._acquire, keys=[k["rec"], k["lease"], k["pend"]],
                         args=[token, str(int(ts)), max(1, int(lease_s * 1000))])
        if not int(res[0]):  # [0, 'pending' | 'leased']
            return None
        _, meta, state_key, outputs_key = res
        if not meta:
            return Grant(token, None)
        doc = json.loads(meta)
        return Grant(token, SequenceMeta(doc["owner"], doc["sequence_id"], int(doc["ts"]),
                                         doc["version"], doc.get("result", {})),
                     blobs=(state_key, outputs_key))

    def _blob(self, grant, i):
        if grant.meta is None or not grant.blobs or not grant.blobs[i]:
            return None
        blob = self._call("load", self.client.get, grant.blobs[i])
        return None if blob is None else unpack_arrays(blob)

    def _remember(self, blob_key: str, state: dict) -> None:
        size = state_bytes(state)
        if size > self._cache_limit:
            return
        with self._cache_lock:
            self._cache[blob_key] = state
            self._cache_bytes += size
            while self._cache_bytes > self._cache_limit:
                _, old = self._cache.popitem(last=False)
                self._cache_bytes -= state_bytes(old)

    def load_state(self, key, grant):
        if grant.meta is not None and grant.blobs and grant.blobs[0]:
            name = grant.blobs[0]
            name = name.decode() if isinstance(name, bytes) else name
            with self._cache_lock:
                state = self._cache.pop(name, None)  # its sequence moves on: one use
                if state is not None:
                    self._cache_bytes -= state_bytes(state)
            if state is not None:
                self.cache_hits += 1
                return state
            self.cache_misses += 1
        return self._blob(grant, 0)

    def load_result(self, key, grant):
        outputs = self._blob(grant, 1)
        return None if outputs is None else (outputs, grant.meta.result)

    def commit(self, key, grant, ticket, ts, version, state, outputs, result, ttl_s, now):
        h, k = self._keys(key)
        expected = "" if grant.meta is None else str(grant.meta.last_ts)
        ttl_ms = max(1, int(ttl_s * 1000))
        blob_s, blob_o = (f"{self._blob_prefix(h)}{grant.token}:{part}" for part in "so")
        keys = [k["rec"], k["lease"], k["pend"], k["tomb"], k["owner"], k["all"], blob_s, blob_o]

        def run():
            if state is None:
                return self._commit(keys=keys, args=[grant.token, ticket or "", expected,
                                                     str(int(ts)), 0, h, "del", "",
                                                     self._blob_prefix(h)])
            meta = json.dumps({"owner": key[0], "sequence_id": key[1], "ts": int(ts),
                               "version": version, "result": result}, separators=(",", ":"))
            pipe = self.client.pipeline(transaction=False)  # one round trip
            pipe.set(blob_s, pack_arrays(state), px=ttl_ms)
            pipe.set(blob_o, pack_arrays(outputs), px=ttl_ms)
            self._commit(keys=keys, args=[grant.token, ticket or "", expected, str(int(ts)),
                                          ttl_ms, h, "put", meta, self._blob_prefix(h)],
                          client=pipe)
            return pipe.execute()[-1]

        out = self._call("commit", run)
        out = out.decode() if isinstance(out, bytes) else str(out)
        if out == "ok" and state is not None and self._cache_limit:
            self._remember(blob_s, state)
        return out

    def release(self, key, grant, ticket, touch_ttl_s, now):
        h, k = self._keys(key)
        touch = "" if touch_ttl_s is None else max(1, int(touch_ttl_s * 1000))
        self._call("release", self._release, keys=[k["rec"], k["lease"], k["pend"], k["tomb"],
                                                   k["owner"], k["all"]],
                   args=["" if grant is None else grant.token, ticket or "", touch, h])

    def delete(self, key):
        h, k = self._keys(key)
        n = self._call("delete", self._delete, keys=[k["rec"], k["lease"], k["tomb"],
                                                     k["owner"], k["all"]],
                       args=[h, self._blob_prefix(h)])
        return int(n) > 0

    def exists(self, key):
        _, k = self._keys(key)
        return bool(self._call("exists", self.client.exists, k["rec"]))

    def live_count(self, owner, local_keys):
        _, k = self._keys((owner, ""))
        stored = self._call("count", self._count, keys=[k["owner"]], args=["members"])
        stored = {m.decode() if isinstance(m, bytes) else m for m in stored}
        return len(stored | {seq_hash(x) for x in local_keys if x[0] == owner})

    def count(self):
        return int(self._call("count", self._count, keys=[f"{self.prefix}all"], args=["count"]))

    def ping(self):
        try:
            self.client.ping()
            return True, "ok"
        except self._redis_errors as exc:
            return False, f"the state store {self.describe()} is unreachable ({exc})"

    def describe(self) -> str:
        parts = urllib.parse.urlsplit(self.url)
        host = parts.hostname or "?"
        return f"redis://{host}:{parts.port or 6379}{parts.path or '/0'}"

    def close(self):
        try:
            self.client.close()
        except Exception:  # noqa: BLE001 - closing never fails a shutdown
            pass


def open_store(spec: str, prefix: str = DEFAULT_PREFIX) -> SequenceStore:
    """``memory`` (or empty) or ``redis://[:password@]host:port/db`` (``rediss://`` for TLS,
    ``unix:///path.sock?db=0``)."""
    spec = (spec or "memory").strip()
    if spec == "memory":
        return MemorySequenceStore()
    scheme = urllib.parse.urlsplit(spec).scheme
    if scheme in ("redis", "rediss", "unix"):
        return RedisSequenceStore(spec, prefix=prefix)
    raise ValueError(f"--state-store must be 'memory' or a redis:// URL, got {spec!r}")


def wait_for_store(store: SequenceStore, timeout_s: float = 30.0) -> None:
    """Block until the store answers (a replica starting beside its Redis)."""
    t_end = time.monotonic() + timeout_s
    while True:
        ok, reason = store.ping()
        if ok:
            return
        if time.monotonic() >= t_end:
            raise ValueError(reason)
        time.sleep(0.5)
