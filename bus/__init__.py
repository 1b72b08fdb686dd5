"""The wire: the DBC (its single source of truth), compiled codecs, frame bit lengths, the lockstep
python-can bus, the bus factory, bus-load accounting and budgets, and fault injection on frames."""
