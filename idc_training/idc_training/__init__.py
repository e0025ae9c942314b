"""Offline training (GEP), closed-loop evaluation and reports for Integrated Decision and Control."""
