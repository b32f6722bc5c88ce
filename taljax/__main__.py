from taljax.cli import entry

entry()
