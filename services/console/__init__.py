"""`iarl console`: the pilot console, a web page to watch an actor and take over its drone (services/console/main.py)."""
