"""Request size limits, enforced by the server before any work and by the client before sending,
and the bounds memd keeps on the work one request may cause (docs/durability.md
states them in one place)."""

# One message on the wire, request or reply.  memd reads a request with zenoh-python's
# ZBytes.to_bytes() (a copy into a fresh bytes object, with the GIL held: eclipse-zenoh 1.10 has
# no buffer protocol), decodes it and encodes its reply, each with the GIL held for time that
# grows with the size: at 64 MB each step held every other thread out for 110-140 ms, at 8 MB for
# 13-18 ms, at 4 MB for about 4 ms (bench/bench_message_size.py, BENCHMARKS.md), so no single
# message may be large enough for that to pass a small retrieval's budget.  The clients split a
# batch that does not fit into consecutive requests (client/transport.py); memd refuses a
# larger request (``too_large``) and a reply it cannot shrink (``payload_too_large``).
MAX_PAYLOAD_BYTES = 8 * 1024 * 1024
# On zenoh's low-latency transport (``--low-latency``), which does not fragment, one message must
# fit one batch: with the default 64 KB batch, a message above about 49,150 bytes (payload, key
# expression and headers) was not delivered and broke the link (zenoh 1.10, loopback, shared
# memory off).  Requests and replies there are held to this payload size, which leaves
# LOW_LATENCY_HEADROOM_BYTES under the batch for the key expression, encoding and headers
# (session.message_limit lowers it for a smaller configured batch).
LOW_LATENCY_MAX_PAYLOAD_BYTES = 40 * 1024
LOW_LATENCY_HEADROOM_BYTES = 16 * 1024
MAX_INSERT_BATCH = 50_000  # entries per insert request
MAX_QUERY_BATCH = 1024  # queries per retrieve request
MAX_TOP_N = 256
MAX_KEY_DIM = 8192
MAX_EXPERTS = 256
MAX_SEGMENT_LEN = 1024
MAX_CAPACITY = 10_000_000
MAX_LIST_LIMIT = 10_000  # entries per ``entries`` page
MAX_NAME_LEN = 64  # bank names and feature-space ids
MAX_TAG_LEN = 256  # robot id, task tag, episode id
MAX_REQUEST_ID_LEN = 64  # an insert's request id: 1 to 64 of [A-Za-z0-9_.:-]
MAX_DEADLINE_MS = 86_400_000.0  # a request's deadline_ms (one day)

# Exactly-once inserts: memd remembers the request ids of the last REQUEST_ID_WINDOW inserts of
# each bank (in RAM and in the database, written in the insert's own transaction); a request id
# older than that is forgotten and its retry is a new insert.
REQUEST_ID_WINDOW = 100_000

# Bounded work per request (memd and LocalMemory.retrieve_many):
# * one search step covers at most SEARCH_CHUNK_WORK multiply-adds (queries x entries x d) and
#   SEARCH_CHUNK_RESULTS results (queries x top_n): a larger retrieval is searched in chunks of
#   queries, the bank's lock released between chunks, so the similarity matrix of any request
#   stays small and other requests run in between (a chunk holds the lock for a few ms);
# * memd answers a request "large" when it needs more than LARGE_CELLS similarities (queries x
#   entries) or more than LARGE_RESULTS results (queries x top_n), or its payload exceeds
#   LARGE_PAYLOAD_BYTES: large requests are served one at a time by their own worker, so small
#   ones never queue behind them;
# * concurrent small retrievals are merged into one batch only up to MERGE_CELLS similarities
#   (and at most MAX_MERGED requests).
# * the large lane holds at most LARGE_LANE_BYTES of request payloads (queued and in service,
#   memd --large-lane-mb); a large request beyond it is refused with ``busy`` before it is
#   decoded (one request is always admitted into an empty lane, whatever its size), so a flood
#   of large requests cannot grow memd's memory without bound (RELIABILITY.md gives the figure).
SEARCH_CHUNK_WORK = 1 << 24
SEARCH_CHUNK_RESULTS = 2048
LARGE_CELLS = 1 << 18
LARGE_RESULTS = 4096
LARGE_PAYLOAD_BYTES = 1 << 20
LARGE_LANE_BYTES = 128 << 20
MERGE_CELLS = 1 << 20
MAX_MERGED = 64
