"""Flight record v2: MCAP files Foxglove opens (docs/record.md).

channels.py: the topics and how a decision becomes their messages (also the live view's); schemas.py: their
JSON schemas; mcap_writer.py / mcap_reader.py: the MCAP format, no dependency; recorder.py: the daemon's sink;
check.py: `lidarpilot record check`.
"""
