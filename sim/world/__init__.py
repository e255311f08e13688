"""Worlds: room geometry and its TOML files (`world`), vectorised ray casting (`raycast`), built-in files."""

from sim.world.world import World, WorldError, load_world, paper_world, parse_world, random_world

__all__ = ["World", "WorldError", "load_world", "paper_world", "parse_world", "random_world"]
