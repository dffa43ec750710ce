"""The synthetic world: scene, aerial products, misregistration, drives, sensors (docs/simulator.md)."""
