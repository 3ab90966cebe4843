"""dancebox workstation tools: motion and music analysis, database building."""
