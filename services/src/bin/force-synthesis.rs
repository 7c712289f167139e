fn main() {
    haptics_services::service_main(haptics_services::force::SERVICE, haptics_services::force::run)
}
