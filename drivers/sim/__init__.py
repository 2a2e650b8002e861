"""Simulated twins and the synthetic rebar-cage RGB-D simulator."""
