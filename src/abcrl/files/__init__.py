"""Files: data files, job files, the journal, --out folders, whole-or-nothing writes.

Imports the core only.
"""
