"""Repositories: every query the use cases and routers run, one module per aggregate.

They read and write through the session they are given and may ``flush`` (to get ids, or to let a
uniqueness constraint speak), but they never commit or roll back: the unit of work that owns the session
does (the API's request dependency, ``session_scope`` in a task).
"""
