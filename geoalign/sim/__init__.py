"""The synthetic world: scene, aerial products, misregistration, drives, sensors (DESIGN §6)."""
