"""The database file and its companions: opening, schema application, lock waiting, holders, scratch folders, scenario selection, merging parts."""
