from leanbake.cli import main

main()
