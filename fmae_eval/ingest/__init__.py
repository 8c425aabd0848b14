"""Reading driving data into the raw DuckDB tables: the one writing loop (`loop`) and what every source
shares (`source`: what a source is; `tables`, `lanes`, `writer`; `lanelet2` maps; `logs`: the pipeline
of drive logs, MCAP files and ROS 2 bags alike). The formats themselves are in fmae_eval/sources."""
