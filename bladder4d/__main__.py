from bladder4d.cli import main

main()
