"""Tests of services/shield."""
