"""Request size limits, enforced by the server before any work and by the client before sending."""

MAX_PAYLOAD_BYTES = 64 * 1024 * 1024  # one request on the wire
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
