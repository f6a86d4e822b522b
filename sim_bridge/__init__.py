"""Everything that stands in for the world: motions, simulated observations, the vehicle emulator, the Zenoh bridge."""
