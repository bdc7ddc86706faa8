"""Fault-injection tests: the database restarting, storage failing, webhook receivers misbehaving."""
