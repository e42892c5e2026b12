from swishbench.cli import main

main()
