"""Clients of the phasematch server: SDK, replay, load tester."""
