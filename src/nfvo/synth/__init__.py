"""Procedural scenes with exact depth, flow, normal flow and pose; layout writers; the on-the-fly dataset."""
