"""Planning algorithms (plain functions) that the stage systems call."""
