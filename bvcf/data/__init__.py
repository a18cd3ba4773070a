"""Demonstrations: collection in ManiSkill's trajectory format, and loading."""
