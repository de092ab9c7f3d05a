"""Pure geometry over numpy arrays: camera projection, planes, point clouds."""
