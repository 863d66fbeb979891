"""Software rendering (numpy z-buffer rasteriser) of meshes into RGB, depth and masks."""
