"""One module per `covert` sub-command. Each defines NAME, HELP, add_arguments(parser) and
run(args) -> int; `covert.cu.cli` discovers them, so adding a command touches no other file."""
