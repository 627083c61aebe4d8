"""`handtrack-process`: recorded videos of several cameras -> MCAP + pose table, offline."""
