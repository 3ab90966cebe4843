"""dancebox appliance: the real-time box (numpy, device libraries, PyOpenGL)."""
