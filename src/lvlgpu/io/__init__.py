"""I/O at the edges: clouds, scan sets, images, meshes, atomic writes."""
