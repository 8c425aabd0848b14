"""Drive logs as scenario windows, whatever their format: `stream` (a log as 10 Hz steps and map
versions, from a reader's records), `mcap_files` (MCAP files as such records), `decoding` (what a
message profile's decoder is), `windows` (steps cut into windows, a window's rows and map crop),
`chunks` (windows as the writing loop's chunks), `source` (a log format as a `Source`)."""
