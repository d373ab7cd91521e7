from dtpipe.cli import main

main()
