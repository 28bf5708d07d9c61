"""Defaults used by more than one part, each written once (torch-free, numpy-free).

Configs, constructors and CLI flags import these instead of repeating the numbers::

    from skillmemo.protocol import defaults
    assert defaults.HALF_LIFE_S == 7 * 86400.0
"""

TOP_N = 4  # entries retrieved per query (FusionConfig.top_n, the study, the fleet robot)
DEADLINE_S = 0.02  # per-chunk retrieval deadline of the runtime policy, seconds (what the study used)
LAM = 0.5  # lambda in g' = lambda*g + (1-lambda)*mean_n v_n[t'] (1 = ignore memory)
HALF_LIFE_S = 7 * 86400.0  # half-life of an entry's recency in the pruning utility: 7 days, seconds
FLUSH_INTERVAL_S = 1.0  # how often usage counters are written; a crash loses at most this much, seconds
CAPACITY = 1000  # M_max of a new bank
DELTA = 0.5  # a new bank's reliability threshold on the mean top-N cosine similarity
MEMD_WORKERS = 4  # worker threads of memd answering queries
CLOCK_TOLERANCE_S = 1.0  # how far memd's and a client's clocks may disagree (see schema's sent_at), seconds
