fn main() {
    haptics_services::service_main(haptics_services::vision::SERVICE, haptics_services::vision::run)
}
