from services.cli import entry

entry()
