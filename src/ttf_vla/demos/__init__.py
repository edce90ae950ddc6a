"""Scripted experts and demonstration collection for behaviour cloning."""
