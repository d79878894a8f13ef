"""MCAP logs: the channel table every writer uses, the tolerant reader, and the Foxglove channels
derived from frames (shared by the recorder, the analysis tools and the launcher)."""
