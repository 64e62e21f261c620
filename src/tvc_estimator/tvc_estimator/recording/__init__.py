"""Recordings: rosbag2 bags (read, write, recover), imports of other formats, and the one
reader that turns any of them into a :class:`tvc_common.trace.Trace`."""
