"""Generated worlds and drives for the demo and the tests."""
