from jaxobs.cli import entry

entry()
