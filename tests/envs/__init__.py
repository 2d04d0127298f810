"""Small PettingZoo environments for the learning-core tests."""
