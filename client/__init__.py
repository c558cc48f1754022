"""The Python client SDK and the `detect` command. Imports nothing of the other packages."""
