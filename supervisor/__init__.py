"""Supervisor side: launching, monitoring, fault injection, results and plots."""
