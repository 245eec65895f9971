from mpmlctl.cli import main

main()
