"""Tests of the mvreg package (mirrors mvreg/)."""
