"""Dataset tools: merge per-key features (`merge_keys`), record scripted LIBERO demos offline (`libero`).

They depend on the policy core, never the other way round.
"""
