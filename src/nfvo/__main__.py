from nfvo.cli import main

main()
