fn main() {
    haptics_services::service_main(haptics_services::bridge::SERVICE, haptics_services::bridge::run)
}
