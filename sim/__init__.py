"""The simulated world: the SAPIEN scene (two Puma 560 arms, a pan/zoom head, a textured
target), its renderers and the pan-motor model."""

import warnings

# On a machine without a GPU, importing sapien warns that it found no system Vulkan loader.
# The world says which renderer it uses instead (sim.render.vulkan_device_available).
warnings.filterwarnings("ignore", message="Failed to find system libvulkan", category=UserWarning)
